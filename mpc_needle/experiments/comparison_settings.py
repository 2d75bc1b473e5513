"""What ``mpc-needle compare`` runs: the grid of controllers, UKF, rates and seeds, per motion or scenario.

Kept apart from :mod:`mpc_needle.experiments.comparison` (which runs it) so that the command line reads its
defaults without loading the engine.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, replace

from ..errors import ParameterError, check_choice, check_range
from ..sim.motion_profiles import PROFILES
from ..sim.phantom import PhantomSettings
from ..sim.plant_settings import PLANT_PRESETS
from .targeting_settings import CONTROLLERS, TargetingSettings

__all__ = ["ComparisonSettings"]


@dataclass(frozen=True)
class ComparisonSettings:
    """What ``compare`` runs.

    Attributes
    ----------
    seeds : int
        Seeds per configuration: ``first_seed`` .. ``first_seed + seeds - 1``.
    first_seed : int
        The first of them (default 0; report on seeds not used for tuning by starting elsewhere).
    motions, controllers : tuple of str
    ukf : tuple of bool
    rates_hz : tuple of float
        Imaging rates, Hz (under ``tracker_kind = "ultrasound"`` the volume rate only: a scenario's own
        ``rate_hz``, else the probe's ``volume_rate_hz``).
    workers : int
        Processes of the local pool (1 runs in this process).
    base : TargetingSettings
        Everything else; by default in the ``realistic`` plant (:mod:`mpc_needle.sim.plant_settings`).
    suite : tuple of TargetingSettings
        A scenario suite (``compare --suite``): each scenario's settings (its motion, plant, tracker, target)
        replace ``base`` and ``motions``, and the grid of controllers, UKF, rates and seeds runs on each.
        Empty: one configuration set per motion of ``motions`` on ``base``.
    floors : bool
        Also run, per scenario (or motion) and seed, the predictive controller as the oracle
        (:attr:`~mpc_needle.experiments.targeting_settings.TargetingSettings.oracle`): its configuration (controller
        ``"oracle"``) is the oracle floor, and each group's verdict applies issue 28's rule 2 against the larger
        of it and the perception floor (:func:`rule2`).
    """

    seeds: int = 2
    first_seed: int = 0
    motions: tuple[str, ...] = PROFILES
    controllers: tuple[str, ...] = CONTROLLERS
    ukf: tuple[bool, ...] = (True, False)
    rates_hz: tuple[float, ...] = (30.0, 1.0)
    workers: int = 2
    base: TargetingSettings = TargetingSettings(phantom=PhantomSettings(plant=PLANT_PRESETS["realistic"]))
    suite: tuple[TargetingSettings, ...] = ()
    floors: bool = False

    def __post_init__(self) -> None:
        src = "compare"
        check_range("seeds", self.seeds, 1, 10_000, src, integer=True)
        check_range("first_seed", self.first_seed, 0, 2**31 - 1, src, integer=True)
        check_range("workers", self.workers, 1, 256, src, integer=True)
        for name, values in (("motions", self.motions), ("controllers", self.controllers), ("ukf", self.ukf),
                             ("rates_hz", self.rates_hz)):
            if not values:
                raise ParameterError(name, list(values), "at least one value", src)
        for m in self.motions:
            check_choice("motions", m, PROFILES, src)
        for c in self.controllers:
            check_choice("controllers", c, CONTROLLERS, src)
        names = [sc.scenario for sc in self.suite]
        if any(not n for n in names) or len(set(names)) != len(names):
            raise ParameterError("suite", names, "scenarios with distinct, non-empty names", src)
        for name, values in (("motions", self.motions), ("controllers", self.controllers), ("ukf", self.ukf),
                             ("rates_hz", self.rates_hz)):
            if len(set(values)) != len(values):
                raise ParameterError(name, list(values), "values without repeats", src)

    def trials(self) -> list[TargetingSettings]:
        """Every trial's settings, in a fixed order."""
        bases = self.suite or tuple(replace(self.base, motion=m) for m in self.motions)
        seeds = range(self.first_seed, self.first_seed + self.seeds)
        # under ultrasound one rate only, the volume rate (a probe does not sweep volumes at 30 Hz): a scenario's
        # own, else the probe's
        def rates(b: TargetingSettings) -> tuple[float, ...]:
            if b.tracker_kind != "ultrasound":
                return self.rates_hz
            return (b.rate_hz if self.suite else b.ultrasound.scanner.probe.volume_rate_hz,)

        out = [replace(b, controller=c, ukf=u, rate_hz=r, seed=sd)
               for b in bases for c, u, r, sd in itertools.product(self.controllers, self.ukf, rates(b), seeds)]
        if self.floors:  # the oracle senses nothing: one configuration per scenario, at the first rate
            out += [replace(b, controller="predictive", ukf=False, oracle=True, rate_hz=rates(b)[0], seed=sd)
                    for b, sd in itertools.product(bases, seeds)]
        return out
