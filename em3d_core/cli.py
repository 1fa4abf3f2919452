"""The ``em3d`` command: one entry point, subcommands from the core and from plugins.

Core subcommands live in :mod:`em3d_core.commands`; ``em3d_sim`` and ``benchmark`` add theirs through
the ``em3d.commands`` entry-point group, so a core-only install still works and the core imports
neither. Bad input (:class:`~em3d_core.errors.InputError`) becomes one line on stderr and exit status 2.

Every subcommand is imported only when it runs (or when ``--help`` lists them): ``em3d reconstruct``
loads its own module and never the entry points of the plugins (em3d_sim, Mitsuba, benchmark, dask).
"""
from __future__ import annotations

import importlib
import importlib.util
import sys

import click

from em3d_core.errors import InputError

#: core subcommands: (module under em3d_core.commands, click command attribute)
CORE_COMMANDS = ("camera", "polarimetry", "reconstruct", "score")


class _Em3dGroup(click.Group):
    """Click group that loads plugin subcommands lazily and maps bad input to exit status 2."""

    def _plugins(self) -> dict[str, object]:
        from importlib.metadata import entry_points

        return {ep.name: ep for ep in entry_points(group="em3d.commands")}

    def list_commands(self, ctx: click.Context) -> list[str]:
        names = set(super().list_commands(ctx))
        names.update(_core_commands())
        names.update(self._plugins())
        return sorted(names)

    def get_command(self, ctx: click.Context, name: str) -> click.Command | None:
        cmd = super().get_command(ctx, name)
        if cmd is not None:
            return cmd
        if name in _core_commands():
            return getattr(importlib.import_module(f"em3d_core.commands.{name}"), name)
        ep = self._plugins().get(name)
        if ep is None:
            return None
        try:
            return ep.load()  # type: ignore[attr-defined]
        except ImportError as exc:
            missing = getattr(exc, "name", None) or str(exc)

            @click.command(name, help=f"(unavailable: {missing} is not installed; pip install 'em3d[sim]')")
            def _unavailable() -> None:
                raise InputError(f"'em3d {name}' needs {missing}; install with: pip install 'em3d[sim]'")
            return _unavailable

    def invoke(self, ctx: click.Context) -> object:
        try:
            return super().invoke(ctx)
        except InputError as exc:
            click.echo(f"em3d: error: {exc}", err=True)
            ctx.exit(2)
        except KeyboardInterrupt:
            click.echo("em3d: interrupted", err=True)
            ctx.exit(130)


@click.group(cls=_Em3dGroup, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(package_name="em3d")
def main() -> None:
    """EM3D: simulate and reconstruct an extended monocular 3D camera.

    A double-helix diffractive lens before a Sony IMX250MZR polarization sensor: absolute depth from the
    rotation of the PSF, normals from polarization, fused into a dense absolute depth map and a
    per-object surface index n_s. Units are metres and radians (degrees only in fields named *_deg);
    the camera frame is OpenCV's (x right, y down, z forward).
    """


def _core_commands() -> tuple[str, ...]:
    """The names of :data:`CORE_COMMANDS` whose module is present (found, not imported)."""
    return tuple(n for n in CORE_COMMANDS if importlib.util.find_spec(f"em3d_core.commands.{n}") is not None)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
