"""The ``em3d`` command: one entry point, subcommands from the core and from plugins.

Core subcommands live in :mod:`em3d_core.commands`; ``em3d_sim`` and ``benchmark`` add theirs through
the ``em3d.commands`` entry-point group, so a core-only install still works and the core imports
neither. Every subcommand runs behind one error boundary: bad input (:class:`~em3d_core.errors.InputError`,
or an OS error on the user's files) becomes one line on stderr and exit status 2, an interrupt one line
and 130, anything else (a bug) one line naming a log file with the traceback and 1.

Every subcommand is imported only when it runs (or when ``--help`` lists them): ``em3d reconstruct``
loads its own module and never the entry points of the plugins (em3d_sim, Mitsuba, benchmark, dask).
"""
from __future__ import annotations

import errno
import importlib
import importlib.util
import os
import sys

import click

from em3d_core.errors import InputError, caused_by_interrupt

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

    def parse_args(self, ctx: click.Context, args: list[str]) -> list[str]:
        ctx.meta["em3d.args"] = list(args)          # for the log of a bug
        return super().parse_args(ctx, args)

    def invoke(self, ctx: click.Context) -> object:
        """Run the subcommand behind the one error boundary of every command.

        Bad input (:class:`InputError`, a usage error such as an unknown option or a bad option value,
        or an OS error on the user's files such as no permission or a full disk): one line, exit status 2. An interrupt: one line, exit status 130. Click's own
        exceptions (usage errors, ``ctx.exit``) and ``SystemExit`` pass. Anything else is a bug: one
        line naming a log file that holds the traceback, exit status 1.
        """
        import warnings

        try:
            with warnings.catch_warnings():
                warnings.showwarning = _warning_line
                return super().invoke(ctx)
        except InputError as exc:
            click.echo(f"em3d: error: {exc}", err=True)
            ctx.exit(2)
        except KeyboardInterrupt:
            click.echo("em3d: interrupted", err=True)
            ctx.exit(130)
        except click.UsageError as exc:       # a bad option or argument: one line too, naming it
            where = exc.ctx.command_path if exc.ctx is not None else "em3d"
            message = "; ".join(line.strip() for line in exc.format_message().splitlines() if line.strip())
            click.echo(f"em3d: error: {message} (see {where} --help)", err=True)
            ctx.exit(exc.exit_code)
        except (click.ClickException, click.exceptions.Exit, click.exceptions.Abort):
            raise
        except Exception as exc:
            if caused_by_interrupt(exc):      # a SIGINT inside an import or a C extension, re-raised as another
                click.echo("em3d: interrupted", err=True)
                ctx.exit(130)
            if isinstance(exc, OSError) and exc.errno in _USER_ERRNOS:
                where = f"{exc.filename}: " if exc.filename else ""
                click.echo(f"em3d: error: {where}{exc.strerror or exc}", err=True)
                ctx.exit(2)
            _report_bug(exc, ctx)
            ctx.exit(1)


def _warning_line(message, category, filename, lineno, file=None, line=None) -> None:
    """A warning for the command's user (a deprecated camera-file layout, a slower fallback) as one
    line on stderr, without the source line Python's default format adds."""
    click.echo(f"em3d: warning: {message}", err=True)


#: OS errors that are the user's to fix (their paths, permissions, disk), not bugs
_USER_ERRNOS = frozenset(getattr(errno, name) for name in (
    "EACCES", "EPERM", "EROFS", "ENOSPC", "EDQUOT", "ENOTDIR", "EISDIR", "ENAMETOOLONG", "ELOOP"))


def _report_bug(exc: BaseException, ctx: click.Context) -> None:
    """Write ``exc``'s traceback and the command line to a new log file in the temporary folder
    (``$TMPDIR``) and say so in one line on stderr; where no log can be written, print the traceback."""
    import shlex
    import tempfile
    import traceback

    text = shlex.join(["em3d", *ctx.meta.get("em3d.args", [])]) + "\n\n" + "".join(traceback.format_exception(exc))
    detail = str(exc).strip().splitlines()
    summary = f"{type(exc).__name__}: {detail[0] if detail else 'no detail'}"
    try:
        fd, log = tempfile.mkstemp(prefix="em3d-crash-", suffix=".log")
        with os.fdopen(fd, "w") as fh:
            fh.write(text)
    except OSError:
        click.echo(text, err=True, nl=False)
        click.echo(f"em3d: internal error ({summary}); this is a bug", err=True)
        return
    click.echo(f"em3d: internal error ({summary}); this is a bug, please report it with the traceback in {log}",
               err=True)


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
