"""What the experiments share: the profile (how big), datasets, trained models, worker processes.

An experiment is a function `run(ctx) -> ExperimentResult`. The `Context` hands out datasets
(from the on-disk cache, generated on demand) and models trained on them, memoised, so
`scarab experiment all` trains the vanilla regressors once for every experiment that uses them.
Nothing here writes outside the dataset cache; figures and reports are written by `report`.

Profiles: `full` is what docs/reproduction.md is generated with (about 15 min on 2 cores);
`quick` a few minutes; `tiny` the test suite's smoke configuration (seconds, numbers
meaningless). How `full` subsamples the seed is written next to each field.
"""
from __future__ import annotations

import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable

import numpy as np

from lab import datasets as ds
from estimator.dynamic import DynamicModel
from lab.logio import JointLog
from estimator.regressors import DEFAULT_HIDDEN, DEFAULT_HISTORY, OneStepRegressor
from lab.training.regressor_fit import train_regressor
from gait.robot import Robot, load_robot

KINDS = ("linear", "poly", "relu")
LABELS = {"dynamic": "analytic (Faigl & Cizek)", "linear": "linear (OLS)", "poly": "polynomial", "relu": "ReLU"}
COLORS = {"dynamic": "#555555", "linear": "#1f77b4", "poly": "#ff7f0e", "relu": "#2ca02c", "threshold": "#9467bd"}


@dataclass(frozen=True)
class Profile:
    name: str
    table3_fraction: float  # of the seed's Table 3 dataset sizes (full: the seed's sizes)
    density_targets: int  # per section 5.11.1 dataset (seed: 1000)
    deploy_cycles: int  # triangle loops per deployment trial
    relu_repeats: int  # ReLU trainings per setting in the sweeps (seed: 10)
    history_sizes: tuple[int, ...]  # seed: 1..9
    hidden_sizes: tuple[int, ...]  # seed: 10..200
    sweep_windows: int | None  # ReLU training windows in the sweeps (None: the whole half)
    size_seconds: tuple[float, ...]  # training-set sizes (seed: 0.1 s .. 30 s)
    size_trials: int  # random training intervals per size (seed: 10)
    timing_runs: int  # repetitions of the prediction-time measurement
    timing_calls: int  # estimator calls per repetition
    walk_distance: float  # m per deployment walk
    relu_max_iter: int


PROFILES = {
    "full": Profile("full", 1.0, ds.FULL_DENSITY_TARGETS, ds.FULL_DEPLOY_CYCLES, 10, tuple(range(1, 10)),
                    (10, 25, 50, 100, 150, 200), 12000, (0.3, 0.5, 1, 2, 5, 10, 20, 30), 10, 15, 2000, 0.6, 500),
    "quick": Profile("quick", 0.3, 40, 3, 2, (1, 3, 5, 7, 9), (10, 50, 100, 200), 5000, (0.3, 1, 3, 10, 30), 4, 7,
                     1000, 0.3, 300),
    "tiny": Profile("tiny", 0.04, 6, 1, 1, (1, 5), (10, 100), 1500, (0.5, 2, 8), 2, 3, 200, 0.1, 60),
}


@dataclass
class Finding:
    """A finding of the seed and whether it holds on our data."""

    claim: str
    holds: bool | None  # None: not comparable
    ours: str

    def as_dict(self) -> dict:
        return {"claim": self.claim, "holds": self.holds, "ours": self.ours}


@dataclass
class ExperimentResult:
    name: str
    title: str
    section: str  # where in the seed
    data: dict  # JSON-serialisable: configuration, our numbers, the seed's numbers
    figures: dict[str, bytes]  # file stem -> PNG bytes
    markdown: str  # the section body; {fig:STEM} marks where a figure goes
    findings: list[Finding] = field(default_factory=list)
    seconds: float = 0.0


class Context:
    def __init__(self, profile: Profile, cache: ds.DatasetCache, jobs: int = 1,
                 say: Callable[[str], None] | None = None):
        self.profile = profile
        self.cache = cache
        self.robot: Robot = cache.robot
        self.jobs = max(1, jobs)
        self.say = say or (lambda msg: print(msg, file=sys.stderr, flush=True))
        self.memo: dict[Any, Any] = {}
        self.generated = (0, 0.0)  # datasets generated in this run, seconds spent on them
        self._logs: dict[str, JointLog] = {}
        self._specs = {s.name: s for s in (
            ds.table3_specs(profile.table3_fraction) + ds.density_specs(profile.density_targets)
            + ds.contact_specs() + ds.deployment_specs(profile.deploy_cycles))}

    @classmethod
    def create(cls, profile: str = "full", cache: str | Path | None = None, jobs: int = 1,
               robot: Robot | None = None, say=None, world=None) -> "Context":
        """`world`: a test reality (`.robot`, `.variant`) the datasets are made in; the tools
        are still told about `robot` (default SCARAB), as a user's would be."""
        root = Path(cache) if cache else ds.default_cache_dir()
        _one_thread()  # OpenBLAS on 2 busy cores: 2 threads made a 3000 x 465 lstsq 20x slower than 1
        return cls(PROFILES[profile], ds.DatasetCache(root, robot or load_robot(), world), jobs, say)

    # --- datasets ---------------------------------------------------------------------------------
    def spec(self, name: str) -> ds.DatasetSpec:
        return self._specs[name]

    def prepare(self, names: Iterable[str]) -> None:
        """Generate the missing datasets, in parallel."""
        specs = [self._specs[n] for n in names]
        missing = [s for s in specs if not self.cache.path(s).is_file()]
        if missing:
            t0 = time.perf_counter()
            self.say(f"generating {len(missing)} dataset(s) in the world ({self.jobs} process(es)) "
                     f"into {self.cache.root} ...")
            self.cache.ensure(missing, self.jobs, progress=lambda f: self.say(f"  datasets: {100 * f:.0f} %"))
            seconds = time.perf_counter() - t0
            self.generated = (self.generated[0] + len(missing), self.generated[1] + seconds)
            self.say(f"  done in {seconds:.0f} s")

    def log(self, name: str) -> JointLog:
        if name not in self._logs:
            self._logs[name] = self.cache.load(self._specs[name])
        return self._logs[name]

    def table3_names(self) -> list[str]:
        return [d.name for d in ds.TABLE3]

    def density_names(self) -> list[str]:
        return [f"{n}ppcm" for n in range(1, 11)] + ["1-10ppcm"]

    def trial_names(self) -> list[str]:
        return [t[0] for t in ds.TRIALS]

    def deploy_names(self) -> list[str]:
        return [s.name for s in ds.deployment_specs(self.profile.deploy_cycles)]

    def split(self, name: str) -> tuple[JointLog, JointLog]:
        """The seed's 0.5:0.5 split: the first half trains, the second tests."""
        key = ("split", name)
        if key not in self.memo:
            log = self.log(name)
            h = len(log) // 2
            self.memo[key] = (log.take(slice(0, h)), log.take(slice(h, len(log))))
        return self.memo[key]

    # --- models -------------------------------------------------------------------------------------
    def analytic(self) -> DynamicModel:
        """The seed's baseline: Table 1/2 parameters, hand-set margins, not fitted to data."""
        return DynamicModel.from_robot(self.robot)

    def regressor(self, kind: str, train: str = "vanilla", history: int = DEFAULT_HISTORY,
                  hidden: int = DEFAULT_HIDDEN, seed: int = 0) -> OneStepRegressor:
        """A regressor trained on the training half of `train` (the whole of a density set)."""
        key = ("model", kind, train, history, hidden, seed)
        if key not in self.memo:
            log = self.split(train)[0] if train in self.table3_names() else self.log(train)
            self.memo[key] = train_regressor(log, kind, history, hidden=hidden, random_state=seed,
                                             max_iter=self.profile.relu_max_iter)
        return self.memo[key]

    def train_many(self, tasks: list[tuple[JointLog, str, dict]]) -> list[OneStepRegressor]:
        """Train (log, kind, kwargs) tasks, `jobs` at a time in worker processes (one BLAS thread
        each, so two workers do not fight over two cores)."""
        tasks = [(log, kind, {"max_iter": self.profile.relu_max_iter, **kw}) for log, kind, kw in tasks]
        if self.jobs <= 1 or len(tasks) <= 1:
            return [train_regressor(log, kind, **kw) for log, kind, kw in tasks]
        import multiprocessing

        with ProcessPoolExecutor(self.jobs, mp_context=multiprocessing.get_context("spawn"),
                                 initializer=_one_thread) as pool:
            return list(pool.map(_train, tasks))


def _one_thread() -> None:
    os.environ["OMP_NUM_THREADS"] = "1"
    try:
        from threadpoolctl import threadpool_limits

        threadpool_limits(1)
    except ImportError:  # sklearn brings threadpoolctl; without it the workers share the cores
        pass


def _train(task) -> OneStepRegressor:
    log, kind, kw = task
    return train_regressor(log, kind, **kw)


def subsample_windows(log: JointLog, windows: int | None, seed: int = 0) -> JointLog:
    """A contiguous stretch of about `windows` rows from a random start (None: all of it):
    the sweeps train the ReLU net on less than the seed did, to fit the time budget."""
    if windows is None or len(log) <= windows:
        return log
    start = int(np.random.default_rng(seed).integers(0, len(log) - windows))
    return log.take(slice(start, start + windows))
