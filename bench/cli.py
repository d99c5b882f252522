"""The ``avcbench`` command line: one click group; each command lives in ``bench/commands/NAME.py``
as a ``click.Command`` named ``command`` and is imported only when it is run (start-up stays fast)."""
from __future__ import annotations

import importlib
import os
import sys

import click

# name -> (module, one-line help). Order is the order `avcbench --help` lists them.
COMMANDS: dict[str, tuple[str, str]] = {
    "demo": ("bench.commands.demo", "Identify the FIR plant, evaluate every controller on sim1 (fir and rig), write runs/demo/."),
    "identify": ("bench.commands.identify", "Identify the 5-in/4-out FIR plant from measurement files."),
    "evaluate": ("bench.commands.evaluate", "Run a controller in closed loop on a plant under a scenario and score it."),
    "train": ("bench.commands.train", "Train an RL agent (ddpg, td3, sac, ppo, reinforce) on a plant."),
    "export": ("bench.commands.export", "Export a controller as a C99 kernel with test bench and benchmark."),
    "diagnose": ("bench.commands.diagnose", "Find what a linear FIR model leaves unexplained in a measurement, and add it."),
    "bench": ("bench.commands.bench", "Run a benchmark suite and write the leaderboard."),
    "perf": ("bench.commands.perf", "Throughput figures of the plants and environments."),
}


class LazyGroup(click.Group):
    def list_commands(self, ctx):
        return list(COMMANDS)

    def get_command(self, ctx, name):
        if name not in COMMANDS:
            return None
        module_name, help_text = COMMANDS[name]
        try:
            module = importlib.import_module(module_name)
        except ModuleNotFoundError as exc:
            if exc.name != module_name:
                raise

            @click.command(name=name, help=help_text + " (not available yet)")
            def missing():
                raise click.ClickException(f"'{name}' is not implemented in this version")

            return missing
        cmd = module.command
        if not cmd.help:
            cmd.help = help_text
        return cmd

    def format_commands(self, ctx, formatter):
        rows = [(name, help_text) for name, (_, help_text) in COMMANDS.items()]
        with formatter.section("Commands"):
            formatter.write_dl(rows)


@click.group(cls=LazyGroup, context_settings={"help_option_names": ["-h", "--help"]})
def cli():
    """avcbench: a benchmark suite for active vibration control (paper: Feng et al. 2022)."""


def main(argv=None):
    """Console entry point. Bad input (``plants.errors.BadInput`` or a click usage error) exits 2 with
    one line on stderr; other failures exit 1."""
    # Single-threaded BLAS unless the user says otherwise: the products here are small, and on a
    # loaded 2-core machine OpenBLAS threads made them 10-30x slower (bench/perf.py measures it).
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    from plants.errors import BadInput

    try:
        rv = cli.main(args=argv, standalone_mode=False)
    except click.exceptions.Abort:
        click.echo("avcbench: aborted", err=True)
        sys.exit(1)
    except click.UsageError as exc:
        click.echo(f"avcbench: error: {exc.format_message()}", err=True)
        sys.exit(2)
    except BadInput as exc:
        click.echo(f"avcbench: error: {exc}", err=True)
        sys.exit(2)
    except click.ClickException as exc:
        click.echo(f"avcbench: error: {exc.format_message()}", err=True)
        sys.exit(1)
    except Exception as exc:
        if not _raised_by_an_interrupt(exc):
            raise
        click.echo("avcbench: aborted", err=True)
        sys.exit(1)
    sys.exit(rv if isinstance(rv, int) else 0)


def _raised_by_an_interrupt(exc: BaseException) -> bool:
    """Whether ``exc`` was raised while a Ctrl-C (KeyboardInterrupt) was being handled: a library's
    handler can replace it (TorchRL's value estimator raises a RuntimeError from inside its except)."""
    seen = set()
    while exc is not None and id(exc) not in seen:
        if isinstance(exc, KeyboardInterrupt):
            return True
        seen.add(id(exc))
        exc = exc.__cause__ or exc.__context__
    return False


if __name__ == "__main__":
    main()
