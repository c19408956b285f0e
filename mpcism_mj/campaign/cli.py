"""``mpcism-mj campaign``'s command line: its options, and its exit status from what went
wrong (usage: ``docs/campaigns.md``). ``--margin KEY`` runs a margin search (``margin``)
instead of a campaign over the same plan.

Exit status: 0 done; 3 with ``--fail-on-violation`` when a run violated a true constraint
within the design's assumption (as ``run --fail-on-violation``; 0.2.0 and before exited 1);
1 with it when runs only diverged or errored, or on a failure outside the runs (a worker
process died, a Dask cluster left without workers, a full disk), the finished runs kept; 2
bad input, one line, nothing written; 130 / 143 / 129 interrupted by SIGINT / SIGTERM /
SIGHUP (the finished runs stay on disk).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

from mpcism_mj.campaign import batch_size, margin, margin_report
from mpcism_mj.campaign.execute import run_campaign
from mpcism_mj.campaign.margin_search import DEFAULT_TOL, ON, Boundary, parse_bracket
from mpcism_mj.campaign.stop import CampaignFailure, Interrupted, Stopper, signal_name
from mpcism_mj.campaign.worker import one_line
from mpcism_mj.errors import ConfigError, OneLineParser


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Add the ``campaign`` subcommand to ``subparsers`` (``argparse`` sub-parsers action)."""
    p = subparsers.add_parser(
        "campaign",
        help="many randomized or gridded runs of one controller file",
        description="Run a plan of randomized / gridded runs of one controller file on a local "
        "process pool or a Dask cluster; gather one table (docs/campaigns.md).",
    )
    p.add_argument("config", help="a name in controllers/ or a path to a TOML file")
    p.add_argument(
        "--runs",
        type=int,
        metavar="N",
        help="runs (per grid point); with --search, the search's budget; with --margin, the "
        "runs at every point (default 1)",
    )
    p.add_argument("--seed", type=int, default=0, metavar="S", help="campaign seed (default 0)")
    p.add_argument(
        "--vary",
        action="append",
        default=[],
        metavar="KEY=DIST",
        help="draw KEY per run: uniform(a,b), normal(mu,sigma), choice(v1,v2,...); "
        "KEY may be a list element, sim.x0[0]",
    )
    p.add_argument(
        "--design",
        metavar="lhs|sobol",
        help="the uniform --vary keys together from a Latin hypercube or a scrambled Sobol' "
        "design of N points (sobol: N a power of 2), seeded from --seed",
    )
    p.add_argument(
        "--grid",
        action="append",
        default=[],
        metavar="KEY=V1,V2,...",
        help="full factorial over these values, crossed with the N runs",
    )
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override one dotted key for every run, as for `run`",
    )
    where = p.add_mutually_exclusive_group()
    where.add_argument(
        "--workers", type=int, metavar="K", help="local worker processes (default: os.cpu_count())"
    )
    where.add_argument(
        "--scheduler", metavar="ADDRESS", help="an existing Dask scheduler, tcp://HOST:PORT"
    )
    p.add_argument(
        "--scheduler-timeout",
        type=float,
        default=10.0,
        metavar="SECONDS",
        help="how long to try to reach the scheduler, and how long its cluster may have no "
        "workers during the campaign (default 10)",
    )
    p.add_argument(
        "--out",
        type=Path,
        metavar="DIR",
        help="campaign folder (default runs/campaign-<config>-<timestamp>)",
    )
    p.add_argument(
        "--resume",
        action="store_true",
        help="continue the campaign in --out DIR: run only the missing indices",
    )
    p.add_argument(
        "--fail-on-violation",
        action="store_true",
        help="exit 3 when a run violated a true constraint within the assumption (as run), "
        "1 when runs only diverged or errored",
    )
    p.add_argument("--keep-traces", action="store_true", help="write DIR/traces/<index>.npz")
    p.add_argument(
        "--batch",
        type=batch_size.parse,
        default=batch_size.AUTO,
        metavar="N|auto",
        help="runs per worker task, simulated together where the scheme allows it, with the "
        "same rows (default auto: up to 100 runs a task when the file's runs batch, else 1; "
        "docs/campaigns.md, Batched runs)",
    )
    p.add_argument(
        "--search",
        metavar="OBJECTIVE",
        help="min:<metric> or max:<metric>: CMA-ES over the --vary box for the "
        "worst case, N runs as the budget",
    )
    p.add_argument(
        "--tradeoff",
        metavar="X,Y",
        help="metrics of the grid's trade-off figure (with --grid; default n_up,x_rms when "
        "n_up varies, else x_rms,min_state_margin)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    margin = p.add_argument_group("margin to failure (docs/campaigns.md)")
    margin.add_argument(
        "--margin",
        metavar="KEY",
        help="bisect the scalar KEY for the smallest value at which a run of the plan fails",
    )
    margin.add_argument(
        "--margin-on",
        choices=ON,
        default="violation",
        help="what fails a run: a true-constraint violation (default) or a residual alarm",
    )
    margin.add_argument(
        "--margin-tol",
        type=float,
        default=DEFAULT_TOL,
        metavar="TOL",
        help=f"relative tolerance of the bisection (default {DEFAULT_TOL:g})",
    )
    margin.add_argument(
        "--bracket", metavar="LO,HI", help="search in [LO, HI] (default: from the assumption up)"
    )
    margin.add_argument(
        "--over",
        metavar="KEY2=a:b:n",
        help="the failure boundary: the margin at n values of KEY2 from a to b",
    )
    return p


# campaign options that a margin search does not take, with why
NOT_WITH_MARGIN = {
    "grid": "--grid (the margin's second key is --over KEY2=a:b:n)",
    "search": "--search",
    "design": "--design (a margin search runs the plan's --vary draws)",
    "resume": "--resume (a margin folder appears only when complete)",
    "tradeoff": "--tradeoff",
    "fail_on_violation": "--fail-on-violation (a margin search looks for failures)",
}
MARGIN_ONLY = {"bracket": "--bracket", "over": "--over"}


def parse_args(argv: list[str]) -> argparse.Namespace:
    """``argv`` after ``mpcism-mj campaign`` -> the namespace ``main`` takes."""
    parser = OneLineParser(prog="mpcism-mj")
    add_parser(parser.add_subparsers(dest="command", required=True))
    return parser.parse_args(["campaign", *argv])


def main(args: argparse.Namespace) -> int:
    """Run the campaign of ``args`` (from ``add_parser``); return the exit status."""
    try:
        with Stopper() as stopper:
            if args.margin is not None:
                return _margin(args, stopper)
            for name, flag in MARGIN_ONLY.items():
                if getattr(args, name) is not None:
                    raise ConfigError(f"{flag} applies to --margin KEY only")
            if args.runs is None:
                raise ConfigError("the following arguments are required: --runs")
            return run_campaign(args, stopper)
    except ConfigError as exc:
        print(f"mpcism-mj: error: {exc}", file=sys.stderr)
        return 2
    except CampaignFailure as exc:
        print(f"mpcism-mj: error: {exc}", file=sys.stderr)
        return 1
    except Interrupted as exc:  # before the campaign folder was made
        name = signal_name(exc.signum)
        what = "margin search stopped" if args.margin else "campaign stopped"
        when = "" if args.margin else " before its first run"
        print(f"mpcism-mj: {what} by {name}{when}; nothing was written", file=sys.stderr)
        return 128 + exc.signum
    except Exception as exc:  # the contract: one line, never a traceback
        print(f"mpcism-mj: error: internal failure ({one_line(exc)})", file=sys.stderr)
        return 1


def _margin(args: argparse.Namespace, stopper: Stopper) -> int:
    """``--margin KEY``: the search, its lines on stdout, exit 0 (``margin``)."""
    for name, flag in NOT_WITH_MARGIN.items():
        if getattr(args, name):
            raise ConfigError(f"--margin {args.margin}: {flag} does not apply to a margin search")
    if args.batch not in (1, batch_size.AUTO):
        raise ConfigError(f"--margin {args.margin}: --batch does not apply to a margin search")
    started = time.perf_counter()
    options = margin.Options(
        config=args.config,
        key=args.margin,
        runs=1 if args.runs is None else args.runs,
        seed=args.seed,
        vary=tuple(args.vary),
        sets=tuple(args.overrides),
        on=args.margin_on,
        bracket=parse_bracket(args.bracket),
        tol=args.margin_tol,
        over=args.over,
        workers=args.workers,
        scheduler=args.scheduler,
        scheduler_timeout=args.scheduler_timeout,
        out=args.out or margin.default_folder(args.config),
        keep_traces=args.keep_traces,
        quiet=args.quiet,
    )
    result = margin.run(options, stopper)
    margins = result.margins if isinstance(result, Boundary) else (result,)
    for found in margins:
        for line in margin_report.verdict(found):
            print(f"margin {found.config}: {line}")
    points = sum(len(m.points) for m in margins)
    runs = sum(len(m.points) * m.runs_per_point for m in margins)
    elapsed = time.perf_counter() - started
    print(
        f"{points} points, {runs} runs ({margins[0].runs_per_point} per point) in {elapsed:.1f} s"
    )
    print(f"margin folder: {options.out.resolve()}")
    return 0


__all__ = ["add_parser", "main", "parse_args"]
