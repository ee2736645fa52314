"""Every Zenoh key expression navtest uses, built in one place.

Layout (one trial):
    navtest/<trial>/base/<base>/rtcm          corrections (schema "rtcm")
    navtest/<trial>/base/<base>/status        base status
    navtest/<trial>/rover/<rover>/fix         fixes (reliable, BLOCK)
    navtest/<trial>/rover/<rover>/status      rover status
    navtest/<trial>/rover/<rover>/journal     the rover's queryable: backfill of lost fixes
    navtest/<trial>/eval/<rover>/live         live metrics of the rover's current run
    navtest/<trial>/eval/<rover>/final        final report of a run (published when it ends)
    navtest/<trial>/eval/<rover>/final/<run>  query a finished run's report by number
    navtest/<trial>/evaluator/<id>/status     evaluator status
    navtest/<trial>/control/<rover>           run start/stop requests
A single wildcard (e.g. `navtest/<trial>/rover/*/fix`) picks up any number of rovers.
"""

from __future__ import annotations

from navtest.errors import ConfigError
from navtest.trial import ID_RE

ROOT = "navtest"


def _id(kind: str, value: str) -> str:
    if value != "*" and value != "**" and not ID_RE.match(value):
        raise ConfigError(f"{kind} id {value!r}: expected letters, digits, '_', '-', '.'")
    return value


def trial_root(trial: str) -> str:
    """`navtest/<trial>`."""
    return f"{ROOT}/{_id('trial', trial)}"


def trial_all(trial: str) -> str:
    """Everything of a trial: `navtest/<trial>/**`."""
    return f"{trial_root(trial)}/**"


def base_rtcm(trial: str, base: str = "*") -> str:
    """Corrections of one base (or all with '*')."""
    return f"{trial_root(trial)}/base/{_id('base', base)}/rtcm"


def base_status(trial: str, base: str = "*") -> str:
    """Status of one base (or all)."""
    return f"{trial_root(trial)}/base/{_id('base', base)}/status"


def rover_fix(trial: str, rover: str = "*") -> str:
    """Fixes of one rover (or all)."""
    return f"{trial_root(trial)}/rover/{_id('rover', rover)}/fix"


def rover_status(trial: str, rover: str = "*") -> str:
    """Status of one rover (or all)."""
    return f"{trial_root(trial)}/rover/{_id('rover', rover)}/status"


def rover_journal(trial: str, rover: str = "*") -> str:
    """The rover's backfill queryable (`get` with `from=<seq>;to=<seq>`; rover_agent.backfill)."""
    return f"{trial_root(trial)}/rover/{_id('rover', rover)}/journal"


def rover_all(trial: str, rover: str) -> str:
    """Every key a rover may publish on (for access control)."""
    return f"{trial_root(trial)}/rover/{_id('rover', rover)}/**"


def base_all(trial: str, base: str) -> str:
    """Every key a base may publish on (for access control)."""
    return f"{trial_root(trial)}/base/{_id('base', base)}/**"


def eval_live(trial: str, rover: str = "*") -> str:
    """Live metrics of a rover (or all)."""
    return f"{trial_root(trial)}/eval/{_id('rover', rover)}/live"


def eval_final(trial: str, rover: str = "*") -> str:
    """Final reports as they are published."""
    return f"{trial_root(trial)}/eval/{_id('rover', rover)}/final"


def eval_final_run(trial: str, rover: str, run: int | str) -> str:
    """A finished run's report (for `get`); run may be '*'."""
    return f"{trial_root(trial)}/eval/{_id('rover', rover)}/final/{run}"


def eval_all(trial: str) -> str:
    """The evaluator's queryable: `navtest/<trial>/eval/**`."""
    return f"{trial_root(trial)}/eval/**"


def evaluator_status(trial: str, evaluator: str = "*") -> str:
    """Status of an evaluator process."""
    return f"{trial_root(trial)}/evaluator/{_id('evaluator', evaluator)}/status"


def control(trial: str, rover: str = "*") -> str:
    """Run start/stop requests for a rover (or all)."""
    return f"{trial_root(trial)}/control/{_id('rover', rover)}"


def control_all(trial: str) -> str:
    """Every control key of a trial."""
    return f"{trial_root(trial)}/control/**"


def parse(key: str) -> tuple[str, str, str, str]:
    """Split `navtest/<trial>/<kind>/<id>/<leaf...>` into (trial, kind, id, leaf)."""
    parts = key.split("/")
    if len(parts) < 4 or parts[0] != ROOT:
        raise ConfigError(f"key {key!r}: expected navtest/<trial>/<kind>/<id>[/...]")
    return parts[1], parts[2], parts[3], "/".join(parts[4:])
