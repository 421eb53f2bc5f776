"""Gait patterns (tripod, wave, pentapod) loaded from `gaits.toml` and validated."""
from __future__ import annotations

from dataclasses import dataclass
from importlib import resources

from gait.robot import LEG_NAMES
from gait.toml_file import parse_toml


@dataclass(frozen=True)
class GaitPattern:
    name: str
    frames: tuple[tuple[int, ...], ...]  # leg indices swinging in each frame

    @property
    def min_support(self) -> int:
        """Fewest legs on the ground in any frame."""
        return len(LEG_NAMES) - max(len(f) for f in self.frames)

    def swinging(self, frame: int) -> tuple[int, ...]:
        return self.frames[frame % len(self.frames)]


def parse_patterns(data: dict) -> dict[str, GaitPattern]:
    patterns = {}
    for name, table in data.items():
        frames = table.get("frames") if isinstance(table, dict) else None
        if not isinstance(frames, list) or not frames:
            raise ValueError(f"gait {name!r}: expected a non-empty list 'frames'")
        legs = [leg for frame in frames for leg in frame]
        unknown = [leg for leg in legs if leg not in LEG_NAMES]
        if unknown:
            raise ValueError(f"gait {name!r}: unknown legs {unknown}")
        if sorted(legs) != sorted(LEG_NAMES):
            raise ValueError(f"gait {name!r}: every leg must swing exactly once per cycle, got {legs}")
        idx = tuple(tuple(LEG_NAMES.index(leg) for leg in frame) for frame in frames)
        patterns[name] = GaitPattern(name, idx)
    return patterns


def load_patterns() -> dict[str, GaitPattern]:
    text = resources.files("gait").joinpath("gaits.toml").read_text()
    return parse_patterns(parse_toml(text, "<gaits.toml>"))


GAITS = load_patterns()
GAIT_NAMES = tuple(GAITS)


def without_leg(pattern: GaitPattern, leg: int) -> GaitPattern:
    """The pattern re-phased over the five other legs: `leg` never swings and its frames are
    dropped (from the pentapod, each remaining leg swings alone, four always support)."""
    frames = tuple(f for f in (tuple(k for k in frame if k != leg) for frame in pattern.frames) if f)
    return GaitPattern(f"{pattern.name}-without-{LEG_NAMES[leg]}", frames)


def gait_pattern(name: str) -> GaitPattern:
    try:
        return GAITS[name]
    except KeyError:
        raise ValueError(f"unknown gait {name!r}; gaits are {', '.join(GAIT_NAMES)}") from None
