"""The campaign folder on disk: ``--out`` checked before anything is planned, and what
``--resume`` may trust of it (``docs/campaigns.md``).

``--resume`` continues a campaign only when the stored ``campaign.json`` is one of the same
spec whose resolved configuration and plan (every run's config hash, model hash, seed, values
and overrides) are this command's; the first difference is named. A run file on disk counts
as finished only when it is a whole run record of this plan's run; any other (cut short,
empty, another run's or another configuration's) runs again, said in one warning line.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from mpcism_mj.campaign import report
from mpcism_mj.campaign.plan import Base, PlannedRun, Spec, seeds
from mpcism_mj.campaign.worker import one_line
from mpcism_mj.errors import ConfigError
from mpcism_mj.running import provenance, results

MAX_NAMED = 5  # broken run files named in the resume warning
_ABSENT = "(absent)"


def check_out(out: Path, spec: Spec, resume: bool) -> dict[str, Any] | None:
    """The campaign folder, before anything is planned: without --resume, absent or empty
    and writable (``results.check_target``); with it, a campaign record of the same spec.
    Returns the stored record (--resume) or None.

    ``out``: the campaign folder (absolute); ``ConfigError`` for any folder that will not do.
    """
    if not resume:
        try:
            taken = out.exists() and (not out.is_dir() or any(out.iterdir()))
        except OSError:  # a name too long, say: check_target names it
            taken = False
        if taken:
            raise ConfigError(f"--out {out}: exists and is not empty; --resume continues it")
        results.check_target(out)
        return None
    results.check_target(out, may_exist=True)
    stored_file = out / "campaign.json"
    if not stored_file.is_file():
        raise ConfigError(f"--resume: {stored_file} not found (not a campaign folder)")
    try:
        stored = json.loads(stored_file.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        reason = getattr(exc, "strerror", None) or one_line(exc)
        raise ConfigError(f"--resume: {stored_file} is not readable JSON ({reason})") from None
    shape_ok = (
        isinstance(stored, dict)
        and isinstance(stored.get("spec"), dict)
        and (stored.get("plan") is None or isinstance(stored.get("plan"), list))
    )
    if not shape_ok:
        raise ConfigError(
            f"--resume: {stored_file} is not a campaign record (expected a JSON object with "
            f"'spec' and 'plan'); start a new campaign"
        )
    for key, value in spec.to_dict().items():
        theirs = stored["spec"].get(key)
        if theirs != value:
            raise ConfigError(
                f"--resume: {out} holds another campaign: {key} {theirs!r} there, {value!r} here"
            )
    runs = out / "runs"
    if runs.exists() and not runs.is_dir():
        raise ConfigError(f"--resume: {runs} is not a folder (the campaign's run files)")
    return stored


def _first_difference(theirs: Any, ours: Any, key: str = "") -> str | None:
    """``"dotted.key: X there, Y here"`` for the first place where two JSON values differ."""
    if isinstance(theirs, dict) and isinstance(ours, dict):
        for k in [*ours, *(k for k in theirs if k not in ours)]:
            found = _first_difference(
                theirs.get(k, _ABSENT), ours.get(k, _ABSENT), f"{key}.{k}" if key else k
            )
            if found:
                return found
        return None
    if theirs == ours:
        return None
    return f"{key or 'the value'}: {_short(theirs)} there, {_short(ours)} here"


def _short(value: Any, width: int = 60) -> str:
    text = repr(value)
    return text if len(text) <= width else text[: width - 3] + "..."


def check_stored_plan(
    stored: dict[str, Any], *, out: Path, base: Base, plan: list[PlannedRun] | None
) -> None:
    """--resume: the resolved configuration of every planned run must be the stored one
    (its config_hash, its model file's hash, its seed, values and overrides); the first run
    that differs is named with the key that differs.

    ``stored``: ``out/campaign.json`` as read by ``check_out``; ``plan``: this command's
    plan with its hashes (None for a search: only the base configuration is compared).
    """
    stored_file = out / "campaign.json"
    advice = "the controller file, the model or the package changed since; start a new campaign"
    if "base_config" not in stored:
        raise ConfigError(
            f"--resume: {stored_file} records no resolved configuration (an older mpcism-mj "
            f"made it), so a changed controller file could not be told; start a new campaign"
        )
    base_diff = _first_difference(stored.get("base_config"), report.json_safe(base.resolved))
    if plan is None:  # a search: its runs are checked one by one (stored_runs)
        if base_diff is not None:
            raise ConfigError(
                f"--resume: the resolved configuration differs from {stored_file}'s at "
                f"{base_diff}: {advice}"
            )
        return
    mine = report.json_safe([r.to_dict() for r in plan])
    theirs = stored["plan"]
    if theirs == mine:
        return
    if not isinstance(theirs, list):
        raise ConfigError(f"--resume: {stored_file} has no plan: {advice}")
    if len(theirs) != len(mine):
        raise ConfigError(
            f"--resume: the plan in {stored_file} has {len(theirs)} runs, this command's "
            f"{len(mine)}: {advice}"
        )
    for entry, ours in zip(theirs, mine, strict=True):
        if entry == ours:
            continue
        if not isinstance(entry, dict):
            raise ConfigError(f"--resume: run {ours['run']} of {stored_file} is not a plan entry")
        key = next(k for k in [*ours, *entry] if entry.get(k, _ABSENT) != ours.get(k, _ABSENT))
        if key == "config_hash" and entry.get(key) is not None and base_diff is not None:
            detail = base_diff
        elif key == "model_sha256":
            model = base.load(plan[ours["run"]].all_overrides()).plant.model
            detail = f"{key}: the model file {model} changed"
        else:
            detail = _first_difference(entry.get(key, _ABSENT), ours.get(key, _ABSENT), key)
        raise ConfigError(
            f"--resume: run {ours['run']} differs from the plan in {stored_file} at {detail}: "
            f"{advice}"
        )


def _record_problem(
    file: Path, index: int, seed: int, run: PlannedRun | None
) -> tuple[str | None, dict[str, Any] | None]:
    """Why ``file`` is not the finished run ``index`` of this plan (None if it is), and the
    record. ``run``: the planned run (None for a search: only the seed is known before)."""
    try:
        text = file.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        return f"unreadable: {getattr(exc, 'strerror', None) or one_line(exc)}", None
    if not text.strip():
        return "empty", None
    try:
        record = json.loads(text)
    except json.JSONDecodeError:
        return "not whole JSON (cut short?)", None
    row = record.get("row") if isinstance(record, dict) else None
    worker = record.get("provenance", {}) if isinstance(record, dict) else None
    shape_ok = (
        isinstance(row, dict)
        and isinstance(row.get("status"), str)
        and isinstance(record.get("overrides"), list)
        and isinstance(worker, dict)
    )
    if not shape_ok:
        return "not a run record", None
    if row.get("run") != index:
        return f"holds run {_short(row.get('run'), 20)}", None
    if row.get("seed") != seed:
        return "another seed than the plan's", None
    if run is None:
        return None, record
    if record["overrides"] != run.all_overrides():
        return "other overrides than the plan's", None
    ran = worker.get("config_hash")
    if ran != run.config_hash and not (ran is None and row["status"].startswith("error")):
        return "another configuration (config_hash) than the plan's", None
    return None, record


def stored_runs(
    *, out: Path, spec: Spec, base: Base, plan: list[PlannedRun] | None
) -> tuple[frozenset[int], str | None]:
    """The indices whose run files in ``out/runs`` are finished runs of this plan, and the
    warning line naming those that are not (None when all are): a run file that is not (cut
    short, empty, another shape, another run's, another configuration's) runs again. A
    search's (``plan`` None) stored run that ran another configuration than its own
    overrides give now is refused (``ConfigError``): the search could not be replayed."""
    folder = out / "runs"
    if not folder.is_dir():
        return frozenset(), None
    run_seeds = [s for s, _ in seeds(spec)]
    done: set[int] = set()
    broken: list[str] = []
    for file in sorted(folder.glob("*.json"), key=lambda f: (len(f.stem), f.stem)):
        if not (file.stem.isdigit() and int(file.stem) < spec.total):
            continue
        index = int(file.stem)
        seed = run_seeds[index % spec.runs]
        run = plan[index] if plan is not None else None
        problem, record = _record_problem(file, index, seed, run)
        if problem is None and record is not None and run is None:
            _check_searched_run(base, index, record)
        if problem is None:
            done.add(index)
        else:
            broken.append(f"runs/{file.name} ({problem})")
    if not broken:
        return frozenset(done), None
    named = ", ".join(broken[:MAX_NAMED])
    more = f" and {len(broken) - MAX_NAMED} more" if len(broken) > MAX_NAMED else ""
    if len(broken) == 1:
        what = f"1 run file in {folder} is not a finished run of this plan and runs again"
    else:
        what = (
            f"{len(broken)} run files in {folder} are not finished runs of this plan and run again"
        )
    return frozenset(done), f"{what}: {named}{more}"


def _check_searched_run(base: Base, index: int, record: dict[str, Any]) -> None:
    overrides = record["overrides"]
    ran = record["provenance"].get("config_hash")
    if ran is None:
        return
    try:
        now = provenance.config_hash(base.load(overrides).to_dict())
    except ConfigError:
        now = None
    if now != ran:
        raise ConfigError(
            f"--resume: run {index} on disk ran another configuration (config_hash) than its "
            f"overrides give now: the controller file or the package changed since, the "
            f"search cannot be replayed; start a new campaign"
        )


__all__ = ["MAX_NAMED", "check_out", "check_stored_plan", "stored_runs"]
