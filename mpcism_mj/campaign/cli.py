"""``mpcism-mj campaign``'s command line: its options, and its exit status from what went
wrong (usage: ``docs/campaigns.md``).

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
from pathlib import Path
from typing import Any

from mpcism_mj.campaign.execute import run_campaign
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
        required=True,
        metavar="N",
        help="runs (per grid point); with --search, the search's budget",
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
    return p


def parse_args(argv: list[str]) -> argparse.Namespace:
    """``argv`` after ``mpcism-mj campaign`` -> the namespace ``main`` takes."""
    parser = OneLineParser(prog="mpcism-mj")
    add_parser(parser.add_subparsers(dest="command", required=True))
    return parser.parse_args(["campaign", *argv])


def main(args: argparse.Namespace) -> int:
    """Run the campaign of ``args`` (from ``add_parser``); return the exit status."""
    try:
        with Stopper() as stopper:
            return run_campaign(args, stopper)
    except ConfigError as exc:
        print(f"mpcism-mj: error: {exc}", file=sys.stderr)
        return 2
    except CampaignFailure as exc:
        print(f"mpcism-mj: error: {exc}", file=sys.stderr)
        return 1
    except Interrupted as exc:  # before the campaign folder was made
        name = signal_name(exc.signum)
        print(
            f"mpcism-mj: campaign stopped by {name} before its first run; nothing was written",
            file=sys.stderr,
        )
        return 128 + exc.signum
    except Exception as exc:  # the contract: one line, never a traceback
        print(f"mpcism-mj: error: internal failure ({one_line(exc)})", file=sys.stderr)
        return 1


__all__ = ["add_parser", "main", "parse_args"]
