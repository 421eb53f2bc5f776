"""The plant interface of the sim-to-real gap diagnosis (`scarab gap`, issue 7).

A *plant* is a fast simulator of one logged mechanism (a SCARAB leg on its block, a servo on a
bench) that the diagnosis replays open loop. Every plant implements `Plant`; the diagnosis
knows nothing else about it. Contract (kept stable; changes stay backward compatible and are
noted here):

* `joints` name the log's `set_<joint>`/`meas_<joint>` columns, in the order of the arrays.
* `period` is the log's sample period (s). Row k of a segment holds the goal sent in tick k and
  the position read in tick k (scarab-log v1), so meas[k] responds to set[k-1].
* `simulate(segments, calibration, effects)` returns, per segment, an (n, J) array of simulated
  measured positions (rad). The replay is free-run: it starts from the segment's measured state
  (row 0 of the result is meas[0]; a plant may also use meas[1] to start with the measured
  velocity) and from then on sees only the commanded positions `set`, never `meas`.
  It must be deterministic and must not modify its inputs. State the measured start does not
  show (a motor's place inside its backlash) may be estimated from `before_set`/`before_meas`,
  the log's rows before the segment (past only; added later, optional for plants).
* `calibration` maps names of `calibration_params()` to values; a missing name means its
  `start`. These are the nominal-model parameters that `--reference` calibrates on the lab log.
* `effects` is a sequence of (EffectSite, values) pairs, values in the order of
  `site.params`; an empty sequence is the plant as calibrated. Two pairs may name the same
  effect at different sites. A plant that cannot model an EffectSite it did not offer raises
  ValueError.
* `effect_sites()` lists every DESIGN 5.3 effect at every site the plant can model; the
  diagnosis fits each one in turn. Parameter bounds (lo, hi) must be physically plausible and
  `start` must lie inside them; values are SI (DESIGN 5.3 units).

Optional (looked up with getattr, so a plant may leave them out):
* `check_log(log) -> list[str]`: warnings about a log this plant should not diagnose
  confidently (e.g. the reference is from another leg); fatal problems raise ValueError.
* `describe() -> str`: one line for the report.
* `resolution: float`: the position sensor's quantum (rad); the diagnosis takes its rounding
  noise (resolution^2 / 12) out of the gap. 0 or absent: none.
* `simulate_many(segments, calibration, effect_sets) -> [set][segment]`: several effect sets in
  one pass (a speed-up only; must equal calling `simulate` per set).
* `simulate_pairs(segments, [(calibration, effects), ...])` (or the same under the name
  `simulate_variants`): the same with a calibration per set (batched calibration fits).
* `gravity_load(q) -> (n, J)` N*m: for the "gravity load" regimes of the localisation.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Mapping, Protocol, Sequence, runtime_checkable

import numpy as np


@dataclass(frozen=True)
class ParamSpec:
    """One fitted parameter, SI units; `lo <= start <= hi`."""

    name: str
    lo: float
    hi: float
    start: float
    unit: str = ""

    def __post_init__(self):
        if not (self.lo <= self.start <= self.hi):
            raise ValueError(f"parameter {self.name}: start {self.start} outside [{self.lo}, {self.hi}]")


@dataclass(frozen=True)
class EffectSite:
    """One DESIGN 5.3 effect at one site (a joint, a link or `all`), with its parameters."""

    effect: str
    site: str
    params: tuple[ParamSpec, ...]

    @property
    def key(self) -> str:
        """`effect:site`, the name used in reports and JSON."""
        return f"{self.effect}:{self.site}"


@dataclass(frozen=True, eq=False)
class Segment:
    """A free-run replay window of consecutive ticks, started from the measured state."""

    set: np.ndarray  # (n, J) commanded, rad
    meas: np.ndarray  # (n, J) measured, rad
    t0: float  # s, time of row 0 in the log
    info: Mapping[str, str] = field(default_factory=dict)  # the log header (source=, key=value) and row
    # The log's rows just before row 0 (same run, no time gap; may be empty): past data a plant
    # may use to estimate hidden state at row 0 (where a motor sits inside its backlash). Never
    # the segment's own future.
    before_set: np.ndarray | None = None
    before_meas: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.set)


Effects = Sequence[tuple[EffectSite, Sequence[float]]]


@runtime_checkable
class Plant(Protocol):
    name: str
    joints: tuple[str, ...]
    period: float

    def calibration_params(self) -> tuple[ParamSpec, ...]: ...

    def effect_sites(self) -> tuple[EffectSite, ...]: ...

    def simulate(self, segments: Sequence[Segment], calibration: Mapping[str, float],
                 effects: Effects) -> list[np.ndarray]: ...


def nominal_calibration(plant: Plant) -> dict[str, float]:
    """The uncalibrated plant: every calibration parameter at its start value."""
    return {p.name: p.start for p in plant.calibration_params()}
