"""Pedestrian demand: how many pedestrians each landmark draws on a given day and time.

A profile per landmark kind gives, for each of the paper's 7 days x 7 times, the probability that
each of a landmark's ``max_pedestrians`` potential visitors is present. A Monte Carlo run draws
every visitor independently, so the count at landmark l is Binomial(max_l, p[kind_l, day, time]):
its mean is the profile times the maximum and it never exceeds the maximum. :func:`count_pmf`
makes that distribution explicit.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from crowdsim.town import LANDMARK_KINDS, Town

DEFAULT_DEMAND = Path(__file__).parent / "data" / "demand.json"

DAYS = ("Mon", "Tue", "Wed", "Thu", "Fri", "Sat", "Sun")
TIMES = ("07:00", "09:00", "11:00", "13:00", "15:00", "17:00", "19:00")
_DAY_ALIASES = {
    **{d.lower(): i for i, d in enumerate(DAYS)},
    **{
        name: i
        for i, name in enumerate(
            ("monday", "tuesday", "wednesday", "thursday", "friday", "saturday", "sunday")
        )
    },
}


class DemandError(ValueError):
    """Bad demand data or a bad day/time; the message names the field and the value."""


def day_index(day, field: str = "day") -> int:
    """Index 0..6 of a day given as 'Mon'..'Sun', a full English name, or an index."""
    if isinstance(day, (int, np.integer)) and not isinstance(day, bool) and 0 <= day < 7:
        return int(day)
    if isinstance(day, str) and day.strip().lower() in _DAY_ALIASES:
        return _DAY_ALIASES[day.strip().lower()]
    raise DemandError(f"{field}: unknown day {day!r}; expected one of {list(DAYS)}")


def time_index(time, field: str = "time") -> int:
    """Index 0..6 of one of the paper's times '07:00'..'19:00' (also '7:00', '17', 17)."""
    hour = None
    if isinstance(time, (int, np.integer)) and not isinstance(time, bool):
        hour = int(time)
    elif isinstance(time, str):
        text = time.strip()
        head, _, tail = text.partition(":")
        if head.isdigit() and (tail in ("", "00")):
            hour = int(head)
    slots = [int(t[:2]) for t in TIMES]
    if hour in slots:
        return slots.index(hour)
    raise DemandError(f"{field}: unknown time {time!r}; expected one of {list(TIMES)}")


@dataclass(frozen=True)
class Demand:
    """Presence probabilities per landmark kind: ``profiles[kind]`` is f64[7 days, 7 times]."""

    profiles: dict
    source: str = ""

    def presence_probability(self, town: Town) -> np.ndarray:
        """f64[L, 7, 7]: per landmark (town order), day and time, P(a visitor is present)."""
        return np.stack([self.profiles[lm.kind] for lm in town.landmarks])

    def expected_counts(self, town: Town) -> np.ndarray:
        """f64[L, 7, 7]: mean pedestrian count per landmark, day and time."""
        maxima = np.array([lm.max_pedestrians for lm in town.landmarks], dtype=np.float64)
        return self.presence_probability(town) * maxima[:, None, None]


def count_pmf(max_pedestrians: int, presence: float) -> np.ndarray:
    """f64[max+1]: the probability of each pedestrian count 0..max (a binomial PMF)."""
    n = int(max_pedestrians)
    k = np.arange(n + 1)
    log_choose = np.array(
        [math.lgamma(n + 1) - math.lgamma(i + 1) - math.lgamma(n - i + 1) for i in k]
    )
    p = float(presence)
    if p <= 0.0:
        return (k == 0).astype(np.float64)
    if p >= 1.0:
        return (k == n).astype(np.float64)
    return np.exp(log_choose + k * math.log(p) + (n - k) * math.log1p(-p))


def parse_demand(doc, source: str = "<dict>") -> Demand:
    """Validate a demand document (parsed JSON) and build a :class:`Demand`."""
    if not isinstance(doc, dict) or not isinstance(doc.get("profiles"), dict):
        raise DemandError(f"demand field 'profiles': missing or not an object (in {source})")
    profiles = {}
    for kind in LANDMARK_KINDS:
        if kind not in doc["profiles"]:
            raise DemandError(f"demand field 'profiles.{kind}': missing (in {source})")
        try:
            table = np.asarray(doc["profiles"][kind], dtype=np.float64)
        except (TypeError, ValueError):
            raise DemandError(
                f"demand field 'profiles.{kind}': not a 7 x 7 table of numbers"
            ) from None
        if table.shape != (len(DAYS), len(TIMES)):
            raise DemandError(
                f"demand field 'profiles.{kind}': shape {table.shape}, expected (7 days, 7 times)"
            )
        bad = np.argwhere(~((table >= 0.0) & (table <= 1.0)))
        if bad.size:
            d, t = bad[0]
            raise DemandError(
                f"demand field 'profiles.{kind}[{DAYS[d]}][{TIMES[t]}]': presence probability "
                f"must lie in [0, 1] (got {table[d, t]!r})"
            )
        profiles[kind] = table
    unknown = sorted(set(doc["profiles"]) - set(LANDMARK_KINDS))
    if unknown:
        raise DemandError(f"demand field 'profiles.{unknown[0]}': unknown landmark kind")
    return Demand(profiles=profiles, source=source)


def load_demand(path: str | Path | None = None) -> Demand:
    """Load and validate a demand JSON file (the shipped default when `path` is None)."""
    file = Path(path) if path is not None else DEFAULT_DEMAND
    try:
        doc = json.loads(file.read_text())
    except OSError as e:
        raise DemandError(f"demand file {str(file)!r}: cannot be read ({e.strerror})") from None
    except json.JSONDecodeError as e:
        raise DemandError(f"demand file {str(file)!r}: not valid JSON ({e})") from None
    return parse_demand(doc, source=str(file))
