"""TOML sweeps: plants x structures x a Ts/PO grid, with search and case options.

A sweep config (read with ``tomllib``)::

    output = "sweep.csv"            # optional, relative to the current folder; -o wins
    [grid]
    ts = [2.0, 3.0, 4.0]            # a list, or {start = 2.0, stop = 4.0, num = 3}
    po = [1.0, 5.0]
    [options]                       # any TuneOptions field but optimizer and objective, and
                                    # any case option but delay and tf, for every plant
    starts = 8
    chunk_size = 64
    criterion = "ise"
    [[plant]]
    name = "third order"
    num = [1]
    den = [1, 3, 3, 1]              # or expr = "exp(-0.5*s)/(s+1)^2"
    delay = 0.0
    structures = ["PI", "PID"]      # or structure = "PID"
    tf = 0.1                        # PIDF only
    ms_max = 1.6                    # any case option: criterion, load_weight, setpoint_weight,
                                    # derivative_weight, ms_max, mt_max, u_max, noise_max,
                                    # sample_time, lower, upper
    [[family]]                      # one controller for all members (robust tuning)
    name = "gain +-40 %"
    expr = "k/(s+1)^3"              # with named parameters, and one of:
    parameters = {k = [0.6, 1.4]}   #   ranges [low, high] (or [low, high, num]) on a grid
    points = 3                      #   of this many points per parameter (default 3),
                                    #   samples = {k = [0.6, 1.0, 1.4]} member by member,
                                    # or members = ["1/(s+1)^3", "1.4/(s+1)^3"] without expr
    aggregate = "max"               # or "mean", with optional weights = [...]
    structure = "PID"               # and any case option, as for a plant

Cases are every plant x structure x Ts x PO, then every family x structure x Ts x PO (each a
robust problem whose row holds the shared gains, the aggregate objective and the worst
member's settling time, overshoot and Ms), numbered by ``case`` in that order; a plant's own
case options win over those of ``[options]``, and the command line's search flags over
``[options]``. A misspelt key anywhere (``chunksize = 4``, say) is a one-line error that names
the valid keys, and every value is validated as :func:`sostiae_jax.tune` validates it. Results
are written after every chunk by :class:`~sostiae_jax.table.ResultStore`, so a killed run leaves
a complete file of finished rows and ``--resume`` skips exactly those.
"""

from __future__ import annotations

import difflib
import sys
from dataclasses import dataclass
from typing import Any

import numpy as np

from .batching import Problem
from .case import CASE_OPTIONS, Case, TuneOptions, make_case, split_options

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

__all__ = ["load_sweep", "Sweep", "OPTION_KEYS", "PLANT_KEYS", "FAMILY_KEYS"]

_TOP_KEYS = ("output", "grid", "options", "plant", "family")
#: Case options that ``[options]`` may set for every plant (``delay`` and ``tf`` belong to a
#: plant, ``name`` and ``target`` to a case).
_SHARED_CASE_OPTIONS = tuple(k for k in CASE_OPTIONS if k not in ("name", "target", "delay", "tf"))
#: Keys of ``[options]``: the search settings a TOML file can hold (not ``optimizer`` or
#: ``objective``, which are Python objects) and the shared case options.
OPTION_KEYS = (
    tuple(k for k in TuneOptions.names() if k not in ("optimizer", "objective"))
    + _SHARED_CASE_OPTIONS
)
#: Keys of a ``[[plant]]`` table.
PLANT_KEYS = ("name", "num", "den", "expr", "structure", "structures") + tuple(
    k for k in CASE_OPTIONS if k not in ("name", "target")
)


#: Keys of a ``[[family]]`` table.
FAMILY_KEYS = (
    "name",
    "expr",
    "parameters",
    "points",
    "samples",
    "members",
    "aggregate",
    "weights",
    "structure",
    "structures",
) + tuple(k for k in CASE_OPTIONS if k not in ("name", "target", "delay"))


def _check_keys(table: Any, valid: tuple[str, ...], where: str) -> dict[str, Any]:
    if not isinstance(table, dict):
        raise ValueError(f"{where}: must be a table of keys ({', '.join(valid)})")
    for key in table:
        if key not in valid:
            close = difflib.get_close_matches(key, valid, n=1)
            hint = f" (did you mean {close[0]}?)" if close else ""
            raise ValueError(f"{where}: unknown key {key!r}{hint}; valid keys: {', '.join(valid)}")
    return table


def _real(value: Any, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ValueError(f"{where}: {value!r} is not a number")
    return float(value)


def _axis(value: Any, name: str) -> list[float]:
    where = f"grid.{name}"
    if isinstance(value, dict):
        _check_keys(value, ("start", "stop", "num"), where)
        if set(value) != {"start", "stop", "num"}:
            raise ValueError(
                f"{where}: give all of start, stop and num, e.g. {{start = 2.0, "
                "stop = 10.0, num = 5}"
            )
        count = value["num"]
        if isinstance(count, bool) or not isinstance(count, int) or count < 1:
            raise ValueError(f"{where}: num={count!r} must be a positive integer")
        start, stop = _real(value["start"], f"{where}.start"), _real(value["stop"], f"{where}.stop")
        return np.linspace(start, stop, count).tolist()
    if isinstance(value, list):
        if not value:
            raise ValueError(f"{where}: the list is empty; give at least one value")
        return [_real(v, where) for v in value]
    return [_real(value, where)]


@dataclass(frozen=True)
class Sweep:
    """A loaded sweep: ``problems`` (every plant x structure x Ts x PO, then every family x
    structure x Ts x PO), ``descriptions`` (per problem its ``case`` number, ``name``,
    ``structure``, ``ts``, ``po``, and ``members`` and ``aggregate`` for a family), the search
    ``options`` and the ``output`` path of the config (``None`` if it has none)."""

    problems: list[Problem]
    descriptions: list[dict[str, Any]]
    options: TuneOptions
    output: str | None

    @property
    def cases(self) -> list[Case]:
        """The plain cases (one-member problems) of the sweep."""
        return [p.lead for p in self.problems if len(p.members) == 1]


def _family(entry: dict[str, Any], where: str) -> list[Any]:
    from .robust import plant_family

    if "members" in entry:
        if any(k in entry for k in ("expr", "parameters", "samples")):
            raise ValueError("give members, or expr with parameters or samples")
        members = entry["members"]
        if not isinstance(members, list) or not all(isinstance(m, str) for m in members):
            raise ValueError('members must be a list of expressions, e.g. ["1/(s+1)"]')
        return members
    if not isinstance(entry.get("expr"), str):
        raise ValueError('give expr = "k/(s+1)^3" with parameters, or members')
    points = entry.get("points", 3)
    if "samples" in entry:
        if "parameters" in entry:
            raise ValueError("give parameters or samples, not both")
        samples = _check_keys(entry["samples"], tuple(entry["samples"]), f"{where}.samples")
        return plant_family(entry["expr"], samples=samples)
    parameters = entry.get("parameters")
    if not isinstance(parameters, dict) or not parameters:
        raise ValueError("give parameters = {k = [0.8, 1.25]} (or samples)")
    return plant_family(entry["expr"], points=points, **parameters)


def _plant(entry: dict[str, Any], where: str) -> Any:
    if "expr" in entry:
        if "num" in entry or "den" in entry:
            raise ValueError(f"{where}: give num and den, or expr, not both")
        if not isinstance(entry["expr"], str):
            raise ValueError(f'{where}: expr must be a string, e.g. expr = "1/(s+1)^2"')
        return entry["expr"]
    if "num" in entry and "den" in entry:
        return (entry["num"], entry["den"])
    raise ValueError(f"{where}: give num and den, or expr")


def _structures(entry: dict[str, Any], where: str) -> list[Any]:
    if "structure" in entry and "structures" in entry:
        raise ValueError(f"{where}: give structure or structures, not both")
    structures = entry.get("structures", [entry.get("structure", "PID")])
    if isinstance(structures, str):
        structures = [structures]
    if not isinstance(structures, list) or not structures:
        raise ValueError(f'{where}: structures must be a non-empty list, e.g. ["PI", "PID"]')
    return structures


def load_sweep(path: str, overrides: dict[str, Any] | None = None) -> Sweep:
    """Read a sweep config (see the module docstring); ``overrides`` are search options from the
    command line, which win over ``[options]``. Every mistake is a one-line ``ValueError``."""
    try:
        with open(path, "rb") as stream:
            config = tomllib.load(stream)
    except OSError as error:
        raise ValueError(f"config: cannot read {path!r} ({error.strerror})") from None
    except tomllib.TOMLDecodeError as error:
        raise ValueError(f"config: {path!r} is not valid TOML ({error})") from None
    _check_keys(config, _TOP_KEYS, "config")
    grid = config.get("grid", {})
    if not isinstance(grid, dict) or "ts" not in grid or "po" not in grid:
        raise ValueError("config: a [grid] table with ts and po is required")
    _check_keys(grid, ("ts", "po"), "grid")
    ts_axis, po_axis = _axis(grid["ts"], "ts"), _axis(grid["po"], "po")
    plants = config.get("plant", [])
    families = config.get("family", [])
    if not isinstance(plants, list) or not isinstance(families, list) or not (plants or families):
        raise ValueError("config: give at least one [[plant]] or [[family]] table")
    raw = dict(_check_keys(config.get("options", {}), OPTION_KEYS, "[options]"))
    shared = {k: raw.pop(k) for k in list(raw) if k in _SHARED_CASE_OPTIONS}
    options = split_options({**raw, **(overrides or {})}, where="option")
    problems: list[Problem] = []
    descriptions: list[dict[str, Any]] = []
    for number, entry in enumerate(plants, start=1):
        where = f"plant {number}"
        _check_keys(entry, PLANT_KEYS, where)
        name = str(entry.get("name", f"plant{number}"))
        plant = _plant(entry, where)
        structures = _structures(entry, where)
        settings = {
            **shared,
            **{k: v for k, v in entry.items() if k in CASE_OPTIONS and k != "name"},
        }
        for structure in structures:
            for ts in ts_axis:
                for po in po_axis:
                    try:
                        case = make_case(plant, ts, po, structure, name=name, **settings)
                    except ValueError as error:
                        raise ValueError(f"{where} ({name}): {error}") from None
                    problems.append(Problem((case,)))
                    descriptions.append(
                        {
                            "case": len(descriptions),
                            "name": name,
                            "structure": case.structure,
                            "ts": ts,
                            "po": po,
                        }
                    )
    for number, entry in enumerate(families, start=1):
        where = f"family {number}"
        _check_keys(entry, FAMILY_KEYS, where)
        name = str(entry.get("name", f"family{number}"))
        try:
            members = _family(entry, where)
            aggregate = str(entry.get("aggregate", "max")).lower()
            from .robust import AGGREGATES, _members, _weights

            if aggregate not in AGGREGATES:
                raise ValueError(f"aggregate={aggregate!r}: choose one of {', '.join(AGGREGATES)}")
            members = _members(members)
            member_weights = _weights(entry.get("weights"), len(members), aggregate)
        except ValueError as error:
            raise ValueError(f"{where} ({name}): {error}") from None
        settings = {
            **shared,
            **{k: v for k, v in entry.items() if k in CASE_OPTIONS and k != "name"},
        }
        for structure in _structures(entry, where):
            for ts in ts_axis:
                for po in po_axis:
                    try:
                        cases = tuple(
                            make_case(m, ts, po, structure, name=f"{name}: {i}", **settings)
                            for i, m in enumerate(members)
                        )
                    except ValueError as error:
                        raise ValueError(f"{where} ({name}): {error}") from None
                    problems.append(Problem(cases, aggregate, member_weights))
                    descriptions.append(
                        {
                            "case": len(descriptions),
                            "name": name,
                            "structure": cases[0].structure,
                            "ts": ts,
                            "po": po,
                            "members": len(cases),
                            "aggregate": aggregate,
                        }
                    )
    output = config.get("output")
    if output is not None and (not isinstance(output, str) or not output.strip()):
        raise ValueError('config: output must be a file name, e.g. output = "sweep.csv"')
    return Sweep(problems, descriptions, options, output)
