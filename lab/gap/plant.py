"""The plant interface of the sim-to-real gap diagnosis (`scarab gap`, issue 7).

A *plant* is a fast simulator of one logged mechanism (a SCARAB leg on its block, a servo on a
bench) that the diagnosis replays open loop. Every plant implements `Plant`; the diagnosis
knows nothing else about it. `simulate(segments, calibration, effects)` returns, per segment,
an (n, J) array of simulated measured positions (rad), free-run from the segment's measured
start on the commanded positions only, deterministic and without modifying its inputs. The
contract is kept stable; changes stay backward compatible and are noted in the design note.

The full contract, required and optional members: docs/design/gap-plant-contract.md.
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
