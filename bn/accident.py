"""The paper's accident network P(Accident | Pedestrians, Night, Weekday, Weather), discretisers.

Inputs (state index order matters, it is what the discretisers return):
  Pedestrians: 4 bins of the pedestrian count within 20 m, lower edges ``PEDESTRIAN_BIN_EDGES``
    (0-2, 3-7, 8-15, 16+).
  Night: 0 = false (day), 1 = true; night is before 07:00 or from 19:00.
  Weekday: 0 = Mon-Thu, 1 = Fri, 2 = Sat, 3 = Sun.
  Weather: 0 = clear, 1 = cloudy, 2 = rain, 3 = fog (``WEATHERS``).
Output: Accident with a state named "yes". Hidden variables and the documented monotonicity
are described in ``bn/data/accident.bif``. Any BIF file with the same input variables
(cardinalities 4, 2, 4, 4) and an Accident variable with a "yes" state can be swapped in.
"""

from __future__ import annotations

import functools
import os
import re
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from .bif import read_bif
from .inference import conditional_table
from .network import Network

__all__ = [
    "ACCIDENT_BIF",
    "DAYS",
    "INPUTS",
    "INPUT_CARDINALITIES",
    "NIGHT_END_HOUR",
    "NIGHT_START_HOUR",
    "OUTPUT",
    "PEDESTRIAN_BIN_EDGES",
    "WEATHERS",
    "WEEKDAY_GROUPS",
    "AccidentNetworkError",
    "DiscretiserError",
    "accident_table",
    "load_accident_network",
    "night_state",
    "pedestrian_bin",
    "weather_state",
    "weekday_state",
]

ACCIDENT_BIF = Path(__file__).resolve().parent / "data" / "accident.bif"
"""Path of the shipped accident network (BIF)."""

INPUTS = ("Pedestrians", "Night", "Weekday", "Weather")
INPUT_CARDINALITIES = {"Pedestrians": 4, "Night": 2, "Weekday": 4, "Weather": 4}
OUTPUT = "Accident"
OUTPUT_STATE = "yes"

PEDESTRIAN_BIN_EDGES = (0, 3, 8, 16)
"""Lower edges of the pedestrian-count bins: [0, 3), [3, 8), [8, 16), [16, inf)."""

NIGHT_START_HOUR = 19
NIGHT_END_HOUR = 7
"""Night is hour < NIGHT_END_HOUR or hour >= NIGHT_START_HOUR."""

DAYS = ("Mon", "Tue", "Wed", "Thu", "Fri", "Sat", "Sun")
WEEKDAY_GROUPS = ("MonThu", "Fri", "Sat", "Sun")
_DAY_TO_STATE = (0, 0, 0, 0, 1, 2, 3)
_FULL_DAYS = ("monday", "tuesday", "wednesday", "thursday", "friday", "saturday", "sunday")

WEATHERS = ("clear", "cloudy", "rain", "fog")


class AccidentNetworkError(ValueError):
    """The network lacks an input or output variable the accident model needs."""


class DiscretiserError(ValueError):
    """A raw input (count, day, hour, weather) that has no state."""


# ------------------------------------------------------------------------------- network
def load_accident_network(path: str | os.PathLike | None = None) -> Network:
    """Read and check an accident network (default: the shipped ``ACCIDENT_BIF``).

    Raises AccidentNetworkError naming what is missing: an input variable among
    Pedestrians(4), Night(2), Weekday(4), Weather(4) or the output Accident with a "yes" state.
    """
    net = read_bif(ACCIDENT_BIF if path is None else path)
    check_accident_network(net)
    return net


def check_accident_network(net: Network) -> Network:
    """Return ``net`` if it has the accident inputs and output, else raise AccidentNetworkError."""
    if not isinstance(net, Network):
        raise TypeError(f"expected a bn.Network, got {type(net).__name__}")
    problems = []
    for v, card in INPUT_CARDINALITIES.items():
        if v not in net.states:
            problems.append(f"input variable {v!r} ({card} states) is missing")
        elif net.cardinality(v) != card:
            problems.append(f"input variable {v!r} has {net.cardinality(v)} states, expected "
                            f"{card}")
    if OUTPUT not in net.states:
        problems.append(f"output variable {OUTPUT!r} is missing")
    elif OUTPUT_STATE not in net.states[OUTPUT]:
        problems.append(f"output variable {OUTPUT!r} has no state {OUTPUT_STATE!r} (states "
                        f"{net.states[OUTPUT]})")
    if problems:
        raise AccidentNetworkError(f"network {net.name!r} is not an accident network: "
                                   + "; ".join(problems))
    return net


@functools.lru_cache(maxsize=8)
def _table64(net: Network) -> np.ndarray:
    table = conditional_table(net, OUTPUT, INPUTS)[..., net.state_index(OUTPUT, OUTPUT_STATE)]
    if np.isnan(table).any():
        idx = tuple(int(i) for i in np.argwhere(np.isnan(table))[0])
        raise AccidentNetworkError(
            f"network {net.name!r}: input combination {dict(zip(INPUTS, idx, strict=True))} has "
            "probability 0, so P(Accident | inputs) is undefined; give every input state a "
            "non-zero prior")
    table.setflags(write=False)
    return table


def accident_table(net: Network | None = None, dtype=np.float32) -> np.ndarray:
    """P(Accident="yes" | Pedestrians, Night, Weekday, Weather): f[4, 2, 4, 4] of ``dtype``.

    Exact (computed in float64, then cast). ``net`` defaults to the shipped network.
    """
    net = load_accident_network() if net is None else check_accident_network(net)
    return np.array(_table64(net), dtype=dtype)


# --------------------------------------------------------------------------- discretisers
def pedestrian_bin(count):
    """Pedestrian-count bin index (0..3) for counts >= 0; same shape as ``count``.

    NumPy / Python input gives NumPy int64 (an ``int`` for a Python scalar) and raises
    DiscretiserError for negative or NaN counts. JAX input (also traced, inside ``jit``) gives
    int32 and is not checked: negative counts land in bin 0.
    """
    edges = PEDESTRIAN_BIN_EDGES[1:]
    if isinstance(count, jax.Array):
        c = jnp.asarray(count)
        return sum((c >= e).astype(jnp.int32) for e in edges)
    scalar = isinstance(count, (int, float, np.integer, np.floating)) and not isinstance(
        count, bool)
    arr = np.asarray(count)
    if arr.dtype.kind not in "iuf":
        raise DiscretiserError(f"pedestrian count must be a number, got {count!r} "
                               f"(dtype {arr.dtype})")
    if arr.size and (np.isnan(arr).any() or (arr < 0).any()):
        bad = arr[np.isnan(arr) | (arr < 0)].ravel()[0]
        raise DiscretiserError(f"pedestrian count must be >= 0, got {bad!r}")
    out = np.searchsorted(np.asarray(edges), arr, side="right").astype(np.int64)
    return int(out) if scalar else out


def weekday_state(day) -> int:
    """Weekday state (0 Mon-Thu, 1 Fri, 2 Sat, 3 Sun) of a day name or index (0 = Mon .. 6).

    Names are case-insensitive, abbreviated ("Mon") or full ("Monday").
    """
    if isinstance(day, str):
        key = day.strip().lower()
        for i, (short, full) in enumerate(zip(DAYS, _FULL_DAYS, strict=True)):
            if key in (short.lower(), full):
                return _DAY_TO_STATE[i]
        raise DiscretiserError(f"unknown day {day!r}; expected one of {DAYS} or a full name")
    if isinstance(day, (int, np.integer)) and not isinstance(day, bool):
        if 0 <= int(day) <= 6:
            return _DAY_TO_STATE[int(day)]
        raise DiscretiserError(f"day index must be 0 (Mon) .. 6 (Sun), got {day!r}")
    raise DiscretiserError(f"day must be a name like 'Mon' or an index 0..6, got {day!r}")


_HHMM = re.compile(r"(\d{1,2}):(\d{2})(?::(\d{2}))?")


def night_state(hour) -> int:
    """Night state (1 = night, before 07:00 or from 19:00; else 0) of an hour 0-23 or "HH:MM"."""
    if isinstance(hour, str):
        m = _HHMM.fullmatch(hour.strip())
        if not m:
            raise DiscretiserError(f"time must be 'HH:MM', got {hour!r}")
        h, minute = int(m.group(1)), int(m.group(2))
        sec = int(m.group(3)) if m.group(3) is not None else 0
        if not (0 <= h <= 23 and 0 <= minute <= 59 and 0 <= sec <= 59):
            raise DiscretiserError(f"time {hour!r} out of range 00:00-23:59")
    elif isinstance(hour, (int, np.integer)) and not isinstance(hour, bool):
        h = int(hour)
        if not 0 <= h <= 23:
            raise DiscretiserError(f"hour must be in 0..23, got {hour!r}")
    else:
        raise DiscretiserError(f"hour must be an int 0..23 or a 'HH:MM' string, got {hour!r}")
    return int(h < NIGHT_END_HOUR or h >= NIGHT_START_HOUR)


def weather_state(name) -> int:
    """Weather state index of a weather name in ``WEATHERS`` (case-insensitive)."""
    if isinstance(name, str):
        key = name.strip().lower()
        if key in WEATHERS:
            return WEATHERS.index(key)
    raise DiscretiserError(f"unknown weather {name!r}; expected one of {WEATHERS}")
