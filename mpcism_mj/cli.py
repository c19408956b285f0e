"""Command line: ``mpcism-mj run CONFIG [--out DIR] [--set KEY=VALUE ...]``, ``reproduce table1``.

``mpcism-mj compare CONFIG [--out DIR] [--set KEY=VALUE ...]``: no ISM vs sign ISM vs
discrete ISM on the same file (``mpcism_mj.compare``).

Exit status 0 on success, 2 on bad input (one line naming the key or file, nothing written),
1 on an internal failure (a diverged run still writes its folder, for the post-mortem), 3
with ``--fail-on-violation`` when a true constraint was violated (status
``constraint_violated``; without the flag such a run exits 0 and says so).
"""

from __future__ import annotations

import argparse
import contextlib
import shlex
import signal
import sys
import warnings
from collections.abc import Iterator
from pathlib import Path

from mpcism_mj.errors import ConfigError, OneLineParser

# The numerical modules (NumPy, SciPy, CasADi, MuJoCo, Pinocchio: seconds to load) are
# imported inside ``main``'s handlers, where a Ctrl-C while they load is caught like one
# during the run: one line and status 130, never a traceback.


@contextlib.contextmanager
def _run_warnings(said: list[str] | None = None, quiet: bool = False) -> Iterator[None]:
    """A run's own warnings (the design's, MPC fallbacks) as one ``warning: ...`` line each
    on stderr, each once, kept in ``said`` too; with ``quiet`` only kept (the run folder's
    metrics.json holds them). The previous warning settings come back afterwards."""
    kept = said if said is not None else []

    def show(message: Warning | str, *_args: object, **_kw: object) -> None:
        if str(message) in kept:  # once per command, whichever run of it said it
            return
        kept.append(str(message))
        if not quiet:
            print(f"warning: {message}", file=sys.stderr)

    with warnings.catch_warnings():
        warnings.simplefilter("once", RuntimeWarning)  # each message once per command
        warnings.showwarning = show
        yield


def _add_common(
    parser: argparse.ArgumentParser, out_help: str, set_help: str, quiet: bool = True
) -> None:
    parser.add_argument("--out", type=Path, help=out_help)
    parser.add_argument(
        "--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE", help=set_help
    )
    if quiet:
        parser.add_argument(
            "--quiet",
            action="store_true",
            help="print nothing on success (no table, progress bar or warnings; the warnings "
            "are kept in metrics.json)",
        )
        parser.add_argument(
            "--progress",
            action="store_true",
            help="a progress bar even when stderr is not a terminal",
        )


class _Version(argparse.Action):
    """``--version``: the provenance record every result file carries, then exit 0."""

    def __init__(self, option_strings: list[str], dest: str, **kwargs: object) -> None:
        super().__init__(option_strings, dest, nargs=0, help="print the versions and exit")

    def __call__(self, parser: argparse.ArgumentParser, *_args: object) -> None:
        from mpcism_mj.running import provenance

        print(provenance.version_text())
        parser.exit(0)


def _parser() -> argparse.ArgumentParser:
    from mpcism_mj.resources import shipped_names

    parser = OneLineParser(prog="mpcism-mj", description=__doc__.splitlines()[0])
    parser.add_argument("--version", action=_Version)
    sub = parser.add_subparsers(dest="command", required=True)
    names = shipped_names("controllers", ".toml")
    run = sub.add_parser("run", help="run one controller file")
    run.add_argument("config", help=f"a name in controllers/ {names} or a path")
    _add_common(
        run,
        "run folder (default runs/<config>-<timestamp>)",
        "override one dotted key with a TOML value, e.g. sim.x0=[1.2,-2.5]",
    )
    run.add_argument(
        "--fail-on-violation",
        action="store_true",
        help="exit 3 when a true state or input constraint was violated",
    )
    run.add_argument(
        "--figures",
        default="png",
        metavar="FORMATS",
        help="the figures' formats, comma-separated: png, pdf, svg; or none (default png)",
    )
    run.add_argument(
        "--dpi", type=float, default=120.0, help="resolution of the PNG figures (default 120)"
    )
    run.add_argument(
        "--fail-outside-assumption",
        action="store_true",
        help="exit 4 when the plant lay outside the design's [assume] bounds",
    )
    compare = sub.add_parser("compare", help="no ISM vs sign ISM vs discrete ISM on one file")
    compare.add_argument("config", help=f"a name in controllers/ {names} or a path")
    _add_common(
        compare,
        "folder for comparison.{md,json,png} (default runs/compare-...)",
        "override one dotted key in every variant",
        quiet=False,
    )
    compare.add_argument(
        "--baselines",
        action="store_true",
        help="add tube MPC, the region of attraction and the adversarial runs (docs/baselines.md)",
    )
    compare.add_argument(
        "--grid-points",
        type=int,
        default=None,
        metavar="N",
        help="values per state of the region's grid of starts (default 21 for two states, "
        "5 beyond); with --baselines",
    )
    rep = sub.add_parser("reproduce", help="reproduce a result of the paper")
    rep.add_argument("target", choices=["table1"], help="table1: Table 1, trigger on and off")
    _add_common(
        rep,
        "output folder (default runs/table1-<timestamp>)",
        "override one dotted key of cart_event_triggered for both runs",
    )
    rep.add_argument(
        "--sweeps", action="store_true", help="also seeds, ISM period and network sweeps"
    )
    from mpcism_mj.campaign import cli as campaign

    campaign.add_parser(sub)
    return parser


def command_line(*words: str, overrides: list[str] = ()) -> str:
    """The command a user can paste into a shell to do it again: every word quoted
    (``shlex``), so a value with spaces, quotes or ``$(...)`` is passed as it was given and
    never run by the shell."""
    sets = [word for text in overrides for word in ("--set", text)]
    return shlex.join(["mpcism-mj", *words, *sets])


def _compare(args: argparse.Namespace) -> int:
    from mpcism_mj import compare
    from mpcism_mj.running import results

    out = args.out or results.default_folder(f"compare-{Path(args.config).stem}")
    results.check_target(out)
    if args.grid_points is not None and not args.baselines:
        raise ConfigError("--grid-points: only with --baselines")
    if args.grid_points is not None and not 2 <= args.grid_points <= 101:
        raise ConfigError(f"--grid-points must be in [2, 101] (both faces), got {args.grid_points}")
    grid = None
    with _run_warnings():
        if args.baselines:
            rows, grid = compare.run_with_baselines(args.config, args.overrides, args.grid_points)
        else:
            rows = compare.run_variants(args.config, args.overrides)
    words = ["compare", args.config, *(["--baselines"] if args.baselines else [])]
    if args.grid_points is not None:
        words += ["--grid-points", str(args.grid_points)]
    command = command_line(*words, overrides=args.overrides)
    compare.write(rows, out, command, grid)
    print(compare.baselines_mod.table(rows, grid) if args.baselines else compare.table(rows))
    print(f"comparison folder: {out}")
    bad = [row.label for row in rows if row.metrics["status"] != "ok"]
    if bad:
        print(f"mpcism-mj: runs not ok: {bad}", file=sys.stderr)
        return 1
    return 0


def _reproduce(args: argparse.Namespace) -> int:
    from mpcism_mj import reproduce
    from mpcism_mj.running import results

    out = args.out or results.default_folder(args.target)
    results.check_target(out)
    with _run_warnings(quiet=args.quiet):
        text = reproduce.table1(
            out, args.overrides, progress=_progress(args, True), with_sweeps=args.sweeps
        )
    if not args.quiet:  # the table is table1.md in the output folder
        print(text, end="")
        print(f"output folder: {out.resolve()}")
    failed = reproduce.failed_rows(out)
    if failed:
        print(f"mpcism-mj: reproduce: runs not ok: {failed}", file=sys.stderr)
        return 1
    return 0


def _run(args: argparse.Namespace) -> int:
    from mpcism_mj import config as config_mod
    from mpcism_mj.running import assumption, plots, results
    from mpcism_mj.running import metrics as metrics_mod
    from mpcism_mj.running.build import build
    from mpcism_mj.running.loop import simulate

    try:
        figures = plots.parse_formats(args.figures)
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    if not (0 < args.dpi <= 1200):
        raise ConfigError(f"--dpi must be in (0, 1200], got {args.dpi:g}")
    cfg = config_mod.load(args.config, args.overrides)
    out = args.out or results.default_folder(cfg.name)
    results.check_target(out)
    said: list[str] = []
    with _run_warnings(said, quiet=args.quiet):
        stack = build(cfg)
        result = simulate(stack, progress=_progress(args, cfg.sim.progress))
    metrics = metrics_mod.compute(stack, result)
    metrics["warnings"] = said  # what the command said (or, with --quiet, kept silent)
    folder = results.write(stack, result, metrics, out, figures, args.dpi)
    if not args.quiet:  # --quiet: nothing on stdout (the run folder has it all)
        print(f"{cfg.name}: {cfg.sim.duration:g} s simulated, scheme {cfg.scheme}")
        print(metrics_mod.format_table(metrics))
        print(f"run folder: {folder}")
    status = metrics["status"]
    flags = metrics_mod.status_flags(status)
    if args.quiet and status != "ok":  # not a success: what --quiet kept back is said now
        for message in said:
            print(f"warning: {message}", file=sys.stderr)
    if metrics_mod.ASSUMPTION_VIOLATED in flags:
        line = assumption.violated_line(metrics["assumption_report"])
        print(f"mpcism-mj: {line}", file=sys.stderr)
    if "constraint_violated" in flags:
        steps = (metrics["state_violation_steps"], metrics["input_violation_steps"])
        print(
            f"mpcism-mj: true constraints violated ({steps[0]} state, {steps[1]} input steps)",
            file=sys.stderr,
        )
    if not flags <= {"ok", "constraint_violated", metrics_mod.ASSUMPTION_VIOLATED}:
        print(f"mpcism-mj: run {status}", file=sys.stderr)
        return 1
    if "constraint_violated" in flags and args.fail_on_violation:
        return 3
    if metrics_mod.ASSUMPTION_VIOLATED in flags and args.fail_outside_assumption:
        return 4
    return 0


def _progress(args: argparse.Namespace, enabled: bool) -> bool | str:
    """The loop's ``progress``: off with --quiet, forced with --progress, else on a terminal."""
    if args.quiet or not enabled:
        return False
    return "always" if args.progress else True


class _Terminated(BaseException):
    """SIGTERM or SIGHUP: unwinds like an exception, so partial outputs are removed."""

    def __init__(self, signum: int) -> None:
        self.signum = signum


def _on_signal(signum: int, _frame: object) -> None:
    raise _Terminated(signum)


def main(argv: list[str] | None = None) -> int:
    previous = {}
    for sig in (signal.SIGTERM, signal.SIGHUP):
        with contextlib.suppress(ValueError):  # not the main thread: leave signals alone
            previous[sig] = signal.signal(sig, _on_signal)
    try:
        args = _parser().parse_args(argv)
        from mpcism_mj.campaign import cli as campaign

        handlers = {
            "compare": _compare,
            "reproduce": _reproduce,
            "run": _run,
            "campaign": campaign.main,
        }
        return handlers[args.command](args)
    except ConfigError as exc:
        print(f"mpcism-mj: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("mpcism-mj: interrupted; nothing was written for the unfinished run", file=sys.stderr)
        return 130
    except _Terminated as exc:
        name = signal.Signals(exc.signum).name
        print(
            f"mpcism-mj: stopped by {name}; nothing was written for the unfinished run",
            file=sys.stderr,
        )
        return 128 + exc.signum
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


if __name__ == "__main__":
    sys.exit(main())
