"""Studies: one-off measurements that inform a design choice of the reconstruction.

A study is not a regression benchmark. It is run by hand when a choice is made or questioned (a
threshold, an estimator, a claim test), and what it prints is quoted where the choice is made (a
setting's docstring, README.md). It is not gated and not part of ``em3d bench``. The benchmark
(``benchmark/``: suites, runner, baselines, report, gates, speed) checks on every change that the
product still does what the studies found.

The studies, each with its command:

``ns_sphere``
    The improved method's surface index n_s on a simulated diffuse_polarized sphere, end to end,
    with refits that remove one error source at a time (``--diagnose``)::

        python -m studies.ns_sphere [--n 1.4 1.6 1.8] [--radius 0.015] [--size 1024] [--diagnose]

``ns_bound``
    The Cramer-Rao lower bound on the relief fit's n_s given only the cue's per-window noise (an
    ideal sphere, perfect polarization)::

        python -m studies.ns_bound [--radius 0.0075 0.015 0.03] [--n 1.4 1.5 1.6 1.7 1.8]

``cue_confidence``
    The diffraction cue's depth error against its confidence over a suite's simulated frames: the
    study behind ``Reconstruction.confidence_threshold``::

        python -m studies.cue_confidence --suite paper --out cue_study/

``cue_bounds``
    The Cramer-Rao bounds on one cue window's depth (blind with the window's leakage: the target;
    blind periodic; known texture) against depth, texture feature size and contrast, through the
    shipped camera's PSF stack::

        python -m studies.cue_bounds --out bounds/ [--mean-counts C] [--window 96] [--quick]

Their tests are in ``tests/studies/``.
"""
