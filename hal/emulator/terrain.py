"""Terrains for the physics world: small frozen dataclasses that emit their own MJCF.

Each terrain gives `mjcf()` -> `MjcfFragment(asset, worldbody)` to be pasted into the world's
model, and `height_at(x, y)` -> the ground height (m) at a world point, for measuring things
(foot clearance, body height over ground); NaN where there is no ground (off a Rough field). Terrain geoms use the MJCF default class
`terrain`, which the world defines (collision bits, friction), so terrains stay pure geometry.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np

TERRAIN_NAMES = ("flat", "steps", "rough")
_FLOOR_HALF = 50.0  # m, half extent of the floor plane (visual only; a plane is infinite)


@dataclass(frozen=True)
class MjcfFragment:
    asset: str
    worldbody: str


def _floor() -> str:
    return f'<geom name="floor" type="plane" size="{_FLOOR_HALF} {_FLOOR_HALF} 0.1" class="terrain"/>'


def _box(name: str, center, half) -> str:
    c = " ".join(f"{v:.6g}" for v in center)
    h = " ".join(f"{v:.6g}" for v in half)
    return f'<geom name="{name}" type="box" pos="{c}" size="{h}" class="terrain"/>'


def _require(ok: bool, message: str) -> None:
    if not ok:
        raise ValueError(message)


@dataclass(frozen=True)
class Flat:
    """An infinite horizontal floor at z = 0."""

    def mjcf(self) -> MjcfFragment:
        return MjcfFragment("", _floor())

    def height_at(self, x: float, y: float) -> float:
        return 0.0


@dataclass(frozen=True)
class Steps:
    """A staircase rising in +x: `count` steps of `height` and `run`, the first at x = `first`.

    The top step continues as a landing `landing` m long; the floor is at z = 0 elsewhere.
    """

    height: float
    run: float = 0.30
    first: float = 0.30
    count: int = 5
    landing: float = 2.0
    width: float = 4.0  # m, extent in y, centred on y = 0

    def __post_init__(self):
        _require(math.isfinite(self.height) and self.height > 0, f"steps: height must be > 0 m, got {self.height}")
        _require(math.isfinite(self.run) and self.run > 0, f"steps: run must be > 0 m, got {self.run}")
        _require(math.isfinite(self.first), f"steps: first must be finite, got {self.first}")
        _require(isinstance(self.count, int) and self.count >= 1, f"steps: count must be an integer >= 1, got {self.count}")
        _require(self.landing >= 0 and self.width > 0, "steps: landing must be >= 0 and width > 0")

    def _extent(self, i: int) -> tuple[float, float]:
        x0 = self.first + i * self.run
        x1 = x0 + self.run + (self.landing if i == self.count - 1 else 0.0)
        return x0, x1

    def mjcf(self) -> MjcfFragment:
        geoms = [_floor()]
        for i in range(self.count):
            x0, x1 = self._extent(i)
            top = (i + 1) * self.height  # full-height boxes: no gaps under the treads
            geoms.append(_box(f"step{i}", ((x0 + x1) / 2, 0.0, top / 2), ((x1 - x0) / 2, self.width / 2, top / 2)))
        return MjcfFragment("", "\n".join(geoms))

    def height_at(self, x: float, y: float) -> float:
        if abs(y) > self.width / 2:
            return 0.0
        for i in reversed(range(self.count)):
            x0, x1 = self._extent(i)
            if x0 <= x <= x1:
                return (i + 1) * self.height
        return 0.0


@dataclass(frozen=True)
class Obstacle:
    """A box of `size_x` x `size_y` footprint and `height`, centred at (x, y) on a flat floor."""

    x: float
    y: float
    size_x: float
    size_y: float
    height: float

    def __post_init__(self):
        for name in ("x", "y", "size_x", "size_y", "height"):
            _require(math.isfinite(getattr(self, name)), f"obstacle: {name} must be finite")
        _require(self.size_x > 0 and self.size_y > 0 and self.height > 0, "obstacle: sizes and height must be > 0 m")

    def mjcf(self) -> MjcfFragment:
        box = _box("obstacle", (self.x, self.y, self.height / 2), (self.size_x / 2, self.size_y / 2, self.height / 2))
        return MjcfFragment("", _floor() + "\n" + box)

    def height_at(self, x: float, y: float) -> float:
        inside = abs(x - self.x) <= self.size_x / 2 and abs(y - self.y) <= self.size_y / 2
        return self.height if inside else 0.0


@dataclass(frozen=True)
class Rough:
    """A heightfield of smooth random bumps: heights within +-amplitude (std ~0.4 amplitude),
    bumps ~`feature` m.

    Reproducible from `seed`. Flat (z = 0) within `clear_radius` of the origin, blending into
    the bumps over about one `feature` length beyond it, so the robot can stand up. The field spans
    x in [x_min, x_max], y in [-half_width, half_width]: room for a 6 m walk in +x.
    """

    amplitude: float = 0.03
    seed: int = 0
    feature: float = 0.08
    clear_radius: float = 0.25
    x_min: float = -1.5
    x_max: float = 7.5
    half_width: float = 1.5
    base: float = 0.05  # m, slab thickness under the lowest point

    def __post_init__(self):
        _require(math.isfinite(self.amplitude) and self.amplitude > 0, f"rough: amplitude must be > 0 m, got {self.amplitude}")
        _require(math.isfinite(self.feature) and self.feature >= 0.01, f"rough: feature must be >= 0.01 m, got {self.feature}")
        _require(math.isfinite(self.clear_radius) and self.clear_radius >= 0, "rough: clear_radius must be >= 0 m")
        _require(self.x_max > self.x_min and self.half_width > 0, "rough: empty extent")

    # Grid: 4 samples per feature length, enough to resolve the bumps for a 1 cm foot.
    @property
    def spacing(self) -> float:
        return self.feature / 4.0

    @cached_property
    def _grid(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(xs, ys, heights[row=y, col=x]) in m."""
        ncol = int(round((self.x_max - self.x_min) / self.spacing)) + 1
        nrow = int(round(2 * self.half_width / self.spacing)) + 1
        xs = np.linspace(self.x_min, self.x_max, ncol)
        ys = np.linspace(-self.half_width, self.half_width, nrow)
        rng = np.random.default_rng(self.seed)
        noise = rng.standard_normal((nrow, ncol))
        # Gaussian low-pass in the frequency domain; sigma = feature/2 gives bumps ~feature wide.
        sigma = self.feature / 2.0
        fy = np.fft.fftfreq(nrow, d=self.spacing)[:, None]
        fx = np.fft.rfftfreq(ncol, d=self.spacing)[None, :]
        smooth = np.fft.irfft2(np.fft.rfft2(noise) * np.exp(-2.0 * (math.pi * sigma) ** 2 * (fx**2 + fy**2)), s=noise.shape)
        # Normalise by the standard deviation, not the maximum (over a field this size the
        # extreme bump would flatten the rest), then squash softly into +-amplitude: heights
        # have a std of about 0.4 amplitude and reach +-0.9 amplitude at 3 sigma.
        smooth = self.amplitude * np.tanh(smooth / (2.0 * smooth.std()))
        # The blend starts 1.5 cells out, so the interpolated surface is flat in the whole disc.
        r = np.hypot(xs[None, :], ys[:, None]) - (self.clear_radius + 1.5 * self.spacing)
        t = np.clip(r / self.feature, 0.0, 1.0)
        heights = smooth * t * t * (3.0 - 2.0 * t)  # smoothstep blend out of the clear disc
        return xs, ys, heights

    def heights(self) -> np.ndarray:
        """The height grid (rows along y, columns along x), m."""
        return self._grid[2].copy()

    def _levels(self) -> tuple[float, float]:
        h = self._grid[2]
        lo, hi = float(h.min()), float(h.max())
        return lo, max(hi - lo, 1e-9)

    def mjcf(self) -> MjcfFragment:
        xs, ys, h = self._grid
        lo, span = self._levels()
        # MuJoCo normalises elevation data to [0, 1] and scales it by size[2]; placing the geom
        # at z = lo maps the grid back to the heights exactly. MJCF lists the rows image-like,
        # the first one at +y, so the rows go in reversed.
        elevation = " ".join(f"{v:.5f}" for v in ((h[::-1] - lo) / span).ravel())
        rx, ry = (self.x_max - self.x_min) / 2, self.half_width
        asset = (
            f'<hfield name="rough" nrow="{len(ys)}" ncol="{len(xs)}" '
            f'size="{rx:.6g} {ry:.6g} {span:.6g} {self.base:.6g}" elevation="{elevation}"/>'
        )
        cx = (self.x_max + self.x_min) / 2
        geom = f'<geom name="rough" type="hfield" hfield="rough" pos="{cx:.6g} 0 {lo:.6g}" class="terrain"/>'
        return MjcfFragment(asset, geom)

    def height_at(self, x: float, y: float) -> float:
        """Height of the triangulated surface MuJoCo collides with; NaN off the field (there is
        no ground there)."""
        xs, ys, h = self._grid
        fx = (x - self.x_min) / self.spacing
        fy = (y + self.half_width) / self.spacing
        if not (0 <= fx <= len(xs) - 1 and 0 <= fy <= len(ys) - 1):
            return math.nan
        c, r = min(int(fx), len(xs) - 2), min(int(fy), len(ys) - 2)
        u, v = fx - c, fy - r
        h00, h01, h10, h11 = h[r, c], h[r, c + 1], h[r + 1, c], h[r + 1, c + 1]
        # Each cell is split along its (r, c)-(r+1, c+1) diagonal, as MuJoCo's hfield collider does.
        if u >= v:
            return float(h00 + u * (h01 - h00) + v * (h11 - h01))
        return float(h00 + v * (h10 - h00) + u * (h11 - h10))


Terrain = Flat | Steps | Rough | Obstacle


def parse_terrain(name: str, seed: int = 0) -> Terrain:
    """The CLI terrain names: flat | steps | rough (rough uses the seed)."""
    if name == "flat":
        return Flat()
    if name == "steps":
        return Steps(height=0.03)
    if name == "rough":
        return Rough(seed=seed)
    raise ValueError(f"unknown terrain {name!r}; choose one of {', '.join(TERRAIN_NAMES)}")
