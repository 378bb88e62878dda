"""Procedural botanical species: random trees with full branch surfaces.

Each species is a :class:`SpeciesParams` preset in :data:`SPECIES`; copy and
change one with :func:`dataclasses.replace`::

    from dataclasses import replace
    tall = replace(SPECIES["conifer"], trunk_length=(20.0, 25.0))
    tree = generate_tree(tall, seed=0)

A tree is drawn with ``numpy.random.default_rng(seed)`` only, so a seed
always gives the same tree. Within a species, samples vary in topology
(children per branch, number of levels), positions ``s``, lengths, branching
angles and phyllotaxis, bending under gravity and towards the light, taper,
and in surface detail a skeleton with a radius cannot hold: elliptic and
lobed sections, bark ridges, buttressed flare at the trunk base, swelling at
junctions, flat leaves with a petiole.

Every generated tree satisfies the project's conventions: ``+z`` up, the
root's base-ring centroid at the origin, every child's base-ring centroid
exactly on its parent's medial axis at ``s``, outward normals, rings uniform
in arc length along each branch, and ``radius * curvature`` of every axis
below :attr:`SpeciesParams.curvature_limit` (no self-intersecting tubes).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import torch

from .._checks import check_float_dtype
from ..structures import MIN_GRID, TreeBatch
from .growth import grow

__all__ = [
    "LevelParams",
    "LeafParams",
    "SectionParams",
    "SpeciesParams",
    "SPECIES",
    "list_species",
    "get_species",
    "tree_seed",
    "generate_tree",
    "generate_trees",
]

Range = tuple[float, float]
PROFILES = ("uniform", "conical", "ellipsoid", "tapered")


def _check_range(owner: str, name: str, value, *, low=0.0, high=math.inf, integer=False) -> None:
    ok = isinstance(value, (tuple, list)) and len(value) == 2
    if ok:
        try:
            a, b = float(value[0]), float(value[1])
        except (TypeError, ValueError):
            ok = False
        else:
            ok = math.isfinite(a) and math.isfinite(b) and low <= a <= b <= high
            if integer:
                ok = ok and a == int(a) and b == int(b)
    if not ok:
        kind = "integers" if integer else "numbers"
        bounds = f" within [{low}, {high}]" if (low, high) != (0.0, math.inf) else " >= 0"
        raise ValueError(f"{owner}.{name} must be a (low, high) pair of {kind} with low <= high{bounds}, got {value!r}")


def _check_fields(obj, specs: dict) -> None:
    owner = type(obj).__name__
    for name, kwargs in specs.items():
        _check_range(owner, name, getattr(obj, name), **kwargs)


@dataclass(frozen=True)
class LevelParams:
    """How the branches of one level grow out of their parents.

    Every field is a ``(low, high)`` range sampled uniformly per branch (per
    parent for ``children``, ``whorl`` and ``divergence``).

    Attributes:
        children: children per parent before scaling by the parent's length
            relative to the longest branch of its level (rounded).
        whorl: branches per node (1: alternate/spiral; 3-6: conifer whorls).
        s: branching zone on the parent, as ``s`` bounds in ``[0, 1]``; nodes
            are spread evenly over it with jitter.
        length: child length relative to the parent's length, times the
            ``length_profile`` along the branching zone.
        length_profile: ``"uniform"``, ``"conical"`` (shorter towards the
            parent's tip), ``"ellipsoid"`` (longest in the middle) or ``"tapered"``.
        angle: branching angle (degrees) between the parent's axis and the child.
        radius: child's base radius relative to the parent's radius at ``s``.
        taper: tip radius over base radius.
        divergence: phyllotactic angle (degrees) between successive nodes
            (137.5 golden spiral, 180 distichous).
        planar: start the phyllotaxis at azimuth 0, so with a divergence of
            180 degrees children lie left and right of a horizontal parent (flat sprays).
        gravity: radians the branch turns down (towards ``-z``) over its length.
        phototropism: radians the branch turns towards the light (up, tilted
            outward by ``SpeciesParams.light_spread``) over its length.
        wiggle: scale (radians) of a smooth random bending.
    """

    children: Range
    length: Range
    angle: Range
    radius: Range = (0.4, 0.6)
    taper: Range = (0.2, 0.4)
    whorl: Range = (1, 1)
    s: Range = (0.2, 0.95)
    length_profile: str = "uniform"
    divergence: Range = (130.0, 145.0)
    planar: bool = False
    gravity: Range = (0.0, 0.0)
    phototropism: Range = (0.0, 0.0)
    wiggle: Range = (0.05, 0.2)

    def __post_init__(self):
        _check_fields(self, {
            "children": {}, "length": {"low": 1e-3}, "angle": {"high": 180.0}, "radius": {"low": 1e-3, "high": 1.0},
            "taper": {"low": 1e-3, "high": 1.0}, "whorl": {"low": 1, "integer": True},
            "s": {"high": 1.0}, "divergence": {"high": 360.0}, "gravity": {}, "phototropism": {},
            "wiggle": {},
        })
        if self.length_profile not in PROFILES:
            raise ValueError(f"LevelParams.length_profile must be one of {PROFILES}, got {self.length_profile!r}")


@dataclass(frozen=True)
class LeafParams:
    """Leaves: branches with a petiole and a flat blade, wide in the middle, tapering to the tip.

    Attributes:
        count: leaves per branch (scaled by the square root of the branch's
            length relative to the trunk).
        on_levels: branch levels that carry leaves (0 = trunk/stem).
        length: leaf length relative to the trunk length, times ``length_profile``.
        width: half-width of the blade relative to the leaf length.
        flatness: blade thickness over its width.
        petiole: fraction of the leaf length taken by the (round) petiole.
        petiole_radius: petiole radius relative to the leaf length.
        whorl: leaves per node (1 alternate, 2 opposite).
        s, divergence, angle, gravity, phototropism, wiggle: as in :class:`LevelParams`.
    """

    count: Range
    length: Range
    on_levels: tuple[int, ...] = (0, 1)
    width: Range = (0.18, 0.3)
    flatness: Range = (0.04, 0.08)
    petiole: Range = (0.15, 0.3)
    petiole_radius: Range = (0.012, 0.02)
    whorl: Range = (1, 1)
    s: Range = (0.15, 0.97)
    length_profile: str = "tapered"
    divergence: Range = (130.0, 145.0)
    angle: Range = (40.0, 70.0)
    gravity: Range = (0.4, 1.0)
    phototropism: Range = (0.0, 0.1)
    wiggle: Range = (0.02, 0.08)

    def __post_init__(self):
        _check_fields(self, {
            "count": {}, "length": {"low": 1e-3}, "width": {"low": 1e-3}, "flatness": {"low": 1e-3, "high": 1.0},
            "petiole": {"high": 0.9}, "petiole_radius": {"low": 1e-4}, "whorl": {"low": 1, "integer": True}, "s": {"high": 1.0},
            "divergence": {"high": 360.0}, "angle": {"high": 180.0}, "gravity": {}, "phototropism": {},
            "wiggle": {},
        })
        if self.length_profile not in PROFILES:
            raise ValueError(f"LeafParams.length_profile must be one of {PROFILES}, got {self.length_profile!r}")
        if not all(isinstance(k, int) and k >= 0 for k in self.on_levels):
            raise ValueError(f"LeafParams.on_levels must be a tuple of levels >= 0, got {self.on_levels!r}")


@dataclass(frozen=True)
class SectionParams:
    """Cross-section detail of woody branches (relative radius modulations, frequencies ``k >= 2``).

    Attributes:
        ellipticity: amplitude of ``cos 2v`` (elliptic sections), axes twisting slowly along the branch.
        lobes: lobe counts; ``lobe_amplitude`` their amplitude, on a
            ``lobe_probability`` fraction of branches.
        ridges: frequencies of bark ridges around the branch; ``ridge_amplitude``
            their amplitude on the trunk, times ``ridge_decay`` per level; they
            twist by ``ridge_twist`` radians and fade in and out along the branch.
        flare: relative radius increase at the trunk base, decaying over
            ``flare_height`` base radii; ``buttresses`` lobes of
            ``buttress_amplitude`` on the flare.
        swelling: relative radius increase at a child's base and on its
            parent around ``s`` (branch collars).
    """

    ellipticity: Range = (0.05, 0.15)
    lobes: Range = (3, 5)
    lobe_amplitude: Range = (0.02, 0.08)
    lobe_probability: float = 0.4
    ridges: Range = (9, 13)
    ridge_amplitude: Range = (0.02, 0.05)
    ridge_decay: float = 0.7
    ridge_twist: Range = (0.0, 1.5)
    flare: Range = (0.0, 0.0)
    flare_height: Range = (1.5, 3.0)
    buttresses: Range = (3, 6)
    buttress_amplitude: Range = (0.0, 0.0)
    swelling: Range = (0.08, 0.2)

    def __post_init__(self):
        _check_fields(self, {
            "ellipticity": {"high": 0.4}, "lobes": {"low": 2, "integer": True}, "lobe_amplitude": {"high": 0.4},
            "ridges": {"low": 2, "integer": True}, "ridge_amplitude": {"high": 0.2}, "ridge_twist": {},
            "flare": {}, "flare_height": {}, "buttresses": {"low": 2, "integer": True},
            "buttress_amplitude": {"high": 0.4}, "swelling": {"high": 1.0},
        })
        for name in ("lobe_probability", "ridge_decay"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and 0.0 <= value <= 1.0):
                raise ValueError(f"SectionParams.{name} must be a number in [0, 1], got {value!r}")
        # the modulations add up on one ring: their sum must leave every radius well above 0
        amplitudes = ("ellipticity", "lobe_amplitude", "ridge_amplitude", "buttress_amplitude")
        total = sum(float(getattr(self, name)[1]) for name in amplitudes)
        if total > 0.6:
            raise ValueError(
                f"SectionParams: the largest ellipticity, lobe, ridge and buttress amplitudes add up to {total:.3g}; "
                "they must add up to at most 0.6, so that sections stay star-shaped with outward normals"
            )


@dataclass(frozen=True)
class SpeciesParams:
    """Every parameter of a species (lengths in metres, angles in degrees unless noted).

    Attributes:
        name, description: the preset's name and a one-line description.
        levels: range of the number of woody levels (1 = trunk only); leaves add one more.
        trunk_length: length of the root branch (trunk, main stem, or the
            short basal branch of a shrub).
        trunk_radius: base radius of the root over its length.
        trunk_taper, trunk_lean, trunk_phototropism, trunk_wiggle: the root's
            tip/base radius, lean from vertical (degrees), straightening
            towards ``+z`` and random bending (radians).
        branches: one :class:`LevelParams` per level below the trunk
            (``branches[0]`` for level 1); the last one is reused for deeper levels.
        leaves: :class:`LeafParams` or ``None``.
        section: :class:`SectionParams`.
        light_spread: outward tilt of the light direction (0 = straight up).
        ground_clearance: height (metres) below which a descending branch is
            pushed outward, so hanging branches trail above the ground (0: off).
        curvature_limit: largest ``radius * curvature`` of an axis (below 1
            means no self-intersection of a tube).
        max_branches: default cap of the branch count.
    """

    name: str
    description: str
    levels: Range
    trunk_length: Range
    trunk_radius: Range
    branches: tuple[LevelParams, ...]
    trunk_taper: Range = (0.3, 0.5)
    trunk_lean: Range = (0.0, 5.0)
    trunk_phototropism: Range = (0.1, 0.3)
    trunk_wiggle: Range = (0.05, 0.15)
    leaves: LeafParams | None = None
    section: SectionParams = field(default_factory=SectionParams)
    light_spread: float = 0.3
    ground_clearance: float = 0.05
    curvature_limit: float = 0.4
    max_branches: int = 4000

    def __post_init__(self):
        _check_fields(self, {
            "levels": {"low": 1, "integer": True}, "trunk_length": {"low": 1e-9}, "trunk_radius": {"low": 1e-9},
            "trunk_taper": {"low": 1e-3, "high": 1.0}, "trunk_lean": {"high": 90.0},
            "trunk_phototropism": {}, "trunk_wiggle": {},
        })
        if not isinstance(self.branches, tuple) or not all(isinstance(b, LevelParams) for b in self.branches):
            raise ValueError(f"SpeciesParams.branches must be a tuple of LevelParams, got {self.branches!r}")
        if self.levels[1] > 1 and not self.branches:
            raise ValueError(f"SpeciesParams.branches must hold at least one LevelParams when levels={self.levels} > 1")
        if self.leaves is not None and not isinstance(self.leaves, LeafParams):
            raise ValueError(f"SpeciesParams.leaves must be a LeafParams or None, got {type(self.leaves).__name__}")
        if not isinstance(self.section, SectionParams):
            raise ValueError(f"SpeciesParams.section must be a SectionParams, got {type(self.section).__name__}")
        if not (isinstance(self.curvature_limit, (int, float)) and 0.0 < self.curvature_limit < 1.0):
            raise ValueError(f"SpeciesParams.curvature_limit must be in (0, 1), got {self.curvature_limit!r}")
        for name in ("light_spread", "ground_clearance"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0.0):
                raise ValueError(f"SpeciesParams.{name} must be a number >= 0, got {value!r}")
        if not (isinstance(self.max_branches, int) and self.max_branches >= 1):
            raise ValueError(f"SpeciesParams.max_branches must be an integer >= 1, got {self.max_branches!r}")


# ------------------------------------------------------------------ presets
_CONIFER = SpeciesParams(
    name="conifer",
    description=(
        "excurrent conifer: straight dominant leader, whorls of short near-horizontal branches "
        "shortening upwards (about 450-2,350 branches, median ~1,100)"
    ),
    levels=(3, 4),
    trunk_length=(10.0, 16.0),
    trunk_radius=(0.014, 0.02),
    trunk_taper=(0.04, 0.08),
    trunk_lean=(0.0, 2.0),
    trunk_phototropism=(0.2, 0.4),
    trunk_wiggle=(0.01, 0.04),
    branches=(
        LevelParams(children=(40, 60), whorl=(3, 6), s=(0.1, 0.97), length=(0.26, 0.34), length_profile="conical",
                    angle=(72.0, 95.0), radius=(0.3, 0.42), taper=(0.08, 0.15), divergence=(25.0, 60.0),
                    gravity=(0.2, 0.5), phototropism=(0.15, 0.35), wiggle=(0.03, 0.1)),
        LevelParams(children=(10, 18), s=(0.08, 0.95), length=(0.28, 0.42), length_profile="tapered",
                    angle=(45.0, 65.0), radius=(0.4, 0.6), taper=(0.15, 0.3), divergence=(170.0, 190.0),
                    planar=True, gravity=(0.15, 0.35), phototropism=(0.0, 0.15), wiggle=(0.05, 0.15)),
        LevelParams(children=(3, 6), s=(0.15, 0.9), length=(0.3, 0.5), length_profile="tapered",
                    angle=(40.0, 60.0), radius=(0.45, 0.6), taper=(0.2, 0.4), divergence=(170.0, 190.0),
                    planar=True, gravity=(0.1, 0.3), wiggle=(0.05, 0.15)),
    ),
    section=SectionParams(ellipticity=(0.04, 0.1), ridges=(10, 14), ridge_amplitude=(0.03, 0.06),
                          flare=(0.35, 0.6), flare_height=(2.0, 4.0), buttresses=(4, 6), buttress_amplitude=(0.1, 0.2)),
    max_branches=4000,
)

_BROADLEAF = SpeciesParams(
    name="broadleaf",
    description=(
        "decurrent broadleaf: "
        "short trunk splitting into competing limbs, spreading rounded crown (about 190-1,700 branches, median ~630)"
    ),
    levels=(4, 5),
    trunk_length=(2.5, 4.0),
    trunk_radius=(0.08, 0.11),
    trunk_taper=(0.55, 0.7),
    trunk_lean=(0.0, 6.0),
    trunk_phototropism=(0.0, 0.15),
    trunk_wiggle=(0.05, 0.12),
    branches=(
        LevelParams(children=(3, 5), s=(0.84, 1.0), length=(1.3, 2.0), angle=(25.0, 48.0), radius=(0.55, 0.75),
                    taper=(0.15, 0.3), divergence=(110.0, 150.0), gravity=(0.1, 0.3), phototropism=(0.1, 0.3),
                    wiggle=(0.1, 0.3)),
        LevelParams(children=(8, 13), s=(0.2, 0.95), length=(0.42, 0.6), length_profile="ellipsoid",
                    angle=(35.0, 60.0), radius=(0.4, 0.55), taper=(0.2, 0.35), gravity=(0.15, 0.4),
                    phototropism=(0.1, 0.3), wiggle=(0.1, 0.3)),
        LevelParams(children=(6, 9), s=(0.2, 0.95), length=(0.4, 0.55), length_profile="ellipsoid",
                    angle=(35.0, 60.0), radius=(0.45, 0.6), taper=(0.25, 0.4), gravity=(0.1, 0.3),
                    phototropism=(0.1, 0.3), wiggle=(0.1, 0.3)),
        LevelParams(children=(6, 9), s=(0.25, 0.95), length=(0.35, 0.5), length_profile="tapered",
                    angle=(30.0, 55.0), radius=(0.5, 0.65), taper=(0.3, 0.45), gravity=(0.05, 0.2),
                    phototropism=(0.1, 0.3), wiggle=(0.1, 0.25)),
    ),
    section=SectionParams(ellipticity=(0.06, 0.16), lobe_probability=0.5, ridges=(8, 12), ridge_amplitude=(0.02, 0.05),
                          flare=(0.3, 0.5), flare_height=(1.5, 3.0), buttresses=(3, 5), buttress_amplitude=(0.12, 0.25),
                          swelling=(0.1, 0.22)),
    light_spread=0.6,
    max_branches=4000,
)

_SHRUB = SpeciesParams(
    name="shrub",
    description=(
        "multi-stemmed shrub: "
        "a very short basal branch with several stems, dense and low (about 30-160 branches, median ~70)"
    ),
    levels=(3, 4),
    trunk_length=(0.06, 0.1),
    trunk_radius=(0.6, 0.9),
    trunk_taper=(0.85, 0.95),
    trunk_lean=(0.0, 3.0),
    trunk_phototropism=(0.0, 0.0),
    trunk_wiggle=(0.0, 0.0),
    branches=(
        LevelParams(children=(4, 9), s=(0.35, 1.0), length=(11.0, 18.0), angle=(5.0, 40.0), radius=(0.2, 0.3),
                    taper=(0.12, 0.25), divergence=(130.0, 145.0), gravity=(0.2, 0.4), phototropism=(0.1, 0.3),
                    wiggle=(0.1, 0.3)),
        LevelParams(children=(5, 8), s=(0.2, 0.95), length=(0.3, 0.5), length_profile="tapered",
                    angle=(30.0, 60.0), radius=(0.4, 0.6), taper=(0.2, 0.4), gravity=(0.1, 0.4),
                    phototropism=(0.1, 0.3), wiggle=(0.1, 0.3)),
        LevelParams(children=(2, 3), s=(0.25, 0.9), length=(0.3, 0.5), angle=(30.0, 55.0), radius=(0.45, 0.6),
                    taper=(0.3, 0.5), gravity=(0.05, 0.2), phototropism=(0.1, 0.3), wiggle=(0.1, 0.3)),
    ),
    section=SectionParams(ellipticity=(0.05, 0.14), lobes=(3, 4), ridges=(7, 10), ridge_amplitude=(0.015, 0.03),
                          swelling=(0.08, 0.16)),
    light_spread=0.8,
    max_branches=1000,
)

_WEEPING = SpeciesParams(
    name="weeping",
    description=(
        "weeping tree: "
        "scaffold limbs arch up, long branchlets hang down under gravity (about 50-340 branches, median ~130)"
    ),
    levels=(3, 4),
    trunk_length=(2.0, 3.2),
    trunk_radius=(0.07, 0.1),
    trunk_taper=(0.5, 0.65),
    trunk_lean=(0.0, 5.0),
    trunk_phototropism=(0.0, 0.2),
    trunk_wiggle=(0.05, 0.12),
    branches=(
        LevelParams(children=(4, 7), s=(0.6, 1.0), length=(1.0, 1.5), angle=(30.0, 55.0), radius=(0.45, 0.65),
                    taper=(0.2, 0.35), gravity=(0.5, 0.8), phototropism=(0.3, 0.6), wiggle=(0.1, 0.25)),
        LevelParams(children=(9, 14), s=(0.15, 1.0), length=(0.6, 1.0), angle=(30.0, 55.0), radius=(0.25, 0.35),
                    taper=(0.25, 0.4), divergence=(165.0, 195.0), planar=True, gravity=(2.8, 3.4),
                    wiggle=(0.05, 0.15)),
        LevelParams(children=(3, 6), s=(0.2, 0.95), length=(0.25, 0.4), angle=(20.0, 40.0), radius=(0.45, 0.6),
                    taper=(0.3, 0.5), gravity=(1.5, 2.5), wiggle=(0.05, 0.15)),
    ),
    section=SectionParams(ellipticity=(0.05, 0.14), ridges=(9, 13), ridge_amplitude=(0.03, 0.06),
                          flare=(0.25, 0.4), buttresses=(3, 5), buttress_amplitude=(0.08, 0.15)),
    light_spread=0.5,
    ground_clearance=0.6,
    max_branches=2000,
)

_HERB = SpeciesParams(
    name="herb",
    description=(
        "herbaceous plant: "
        "thin stem and side shoots bearing flat leaves with petioles (9-18 branches)"
    ),
    levels=(2, 2),
    trunk_length=(0.3, 0.6),
    trunk_radius=(0.012, 0.018),
    trunk_taper=(0.4, 0.6),
    trunk_lean=(0.0, 8.0),
    trunk_phototropism=(0.1, 0.3),
    trunk_wiggle=(0.05, 0.2),
    branches=(
        LevelParams(children=(1, 2), s=(0.3, 0.75), length=(0.3, 0.5), angle=(30.0, 50.0), radius=(0.5, 0.7),
                    taper=(0.4, 0.6), gravity=(0.1, 0.3), phototropism=(0.2, 0.5), wiggle=(0.05, 0.2)),
    ),
    leaves=LeafParams(count=(4.0, 7.0), length=(0.25, 0.4), on_levels=(0, 1)),
    section=SectionParams(ellipticity=(0.05, 0.12), lobes=(4, 6), lobe_probability=0.6, ridges=(6, 9),
                          ridge_amplitude=(0.02, 0.04), ridge_decay=1.0, swelling=(0.15, 0.3)),
    light_spread=0.3,
    max_branches=100,
)

_BENCHMARK = SpeciesParams(
    name="benchmark",
    description="large broadleaf for speed tests: five levels, capped at 15,000 branches",
    levels=(5, 5),
    trunk_length=(3.0, 4.0),
    trunk_radius=(0.09, 0.11),
    trunk_taper=(0.55, 0.7),
    trunk_lean=(0.0, 4.0),
    trunk_phototropism=(0.0, 0.15),
    trunk_wiggle=(0.05, 0.12),
    branches=(
        LevelParams(children=(5, 7), s=(0.84, 1.0), length=(1.4, 2.0), angle=(25.0, 48.0), radius=(0.55, 0.7),
                    taper=(0.15, 0.3), gravity=(0.1, 0.3), phototropism=(0.1, 0.3), wiggle=(0.1, 0.3)),
        LevelParams(children=(14, 18), s=(0.15, 0.95), length=(0.42, 0.6), length_profile="ellipsoid",
                    angle=(35.0, 60.0), radius=(0.4, 0.55), taper=(0.2, 0.35), gravity=(0.15, 0.4),
                    phototropism=(0.1, 0.3), wiggle=(0.1, 0.3)),
        LevelParams(children=(12, 15), s=(0.15, 0.95), length=(0.4, 0.55), length_profile="ellipsoid",
                    angle=(35.0, 60.0), radius=(0.45, 0.6), taper=(0.25, 0.4), gravity=(0.1, 0.3),
                    phototropism=(0.1, 0.3), wiggle=(0.1, 0.3)),
        LevelParams(children=(22, 30), s=(0.15, 0.95), length=(0.35, 0.5), length_profile="tapered",
                    angle=(30.0, 55.0), radius=(0.5, 0.65), taper=(0.3, 0.45), gravity=(0.05, 0.2),
                    phototropism=(0.1, 0.3), wiggle=(0.1, 0.25)),
    ),
    section=_BROADLEAF.section,
    light_spread=0.6,
    max_branches=15000,
)

SPECIES: dict[str, SpeciesParams] = {
    p.name: p for p in (_CONIFER, _BROADLEAF, _SHRUB, _WEEPING, _HERB, _BENCHMARK)
}
"""The presets by name; ``benchmark`` (up to 15,000 branches, for speed tests) comes last."""


def list_species() -> list[str]:
    """Names of the presets in :data:`SPECIES` (``benchmark``, the large speed-test preset, last)."""
    return list(SPECIES)


def get_species(species: str | SpeciesParams) -> SpeciesParams:
    """The :class:`SpeciesParams` of a preset name (or ``species`` itself); unknown names list the valid ones."""
    if isinstance(species, SpeciesParams):
        return species
    if isinstance(species, str):
        try:
            return SPECIES[species]
        except KeyError:
            raise ValueError(f"unknown species {species!r}; valid names: {', '.join(SPECIES)}") from None
    raise TypeError(f"species must be a preset name or a SpeciesParams, got {type(species).__name__}")


def tree_seed(seed: int, index: int) -> int:
    """Seed of tree ``index`` of a set drawn with ``seed`` (:func:`generate_trees`, datasets, the CLI).

    Derived from ``(seed, index)`` with :class:`numpy.random.SeedSequence`, so
    tree ``index`` is the same whatever the size of the set.
    """
    _check_seed(seed)
    if not isinstance(index, (int, np.integer)) or isinstance(index, bool) or index < 0:
        raise ValueError(f"index must be an integer >= 0, got {index!r}")
    return int(np.random.SeedSequence([int(seed), int(index)]).generate_state(1, np.uint64)[0])


def _check_seed(seed) -> None:
    if not isinstance(seed, (int, np.integer)) or isinstance(seed, bool) or seed < 0:
        raise ValueError(f"seed must be an integer >= 0, got {seed!r}")


def _check_grid(grid) -> tuple[int, int]:
    ok = isinstance(grid, (tuple, list)) and len(grid) == 2  # an int is refused here too, by name
    ok = ok and all(isinstance(g, (int, np.integer)) and not isinstance(g, bool) and g >= MIN_GRID for g in grid)
    if not ok:
        raise ValueError(f"grid must be (H, W) with integers >= {MIN_GRID}, got {grid!r}")
    return int(grid[0]), int(grid[1])


def check_options(params: SpeciesParams, grid, dtype, max_branches) -> tuple[int, int, int]:
    """``(H, W, branch cap)`` of generation options, or a ValueError naming the bad one."""
    H, W = _check_grid(grid)
    check_float_dtype("dtype", dtype)
    if max_branches is None:
        return H, W, params.max_branches
    if isinstance(max_branches, (int, np.integer)) and not isinstance(max_branches, bool) and max_branches >= 1:
        return H, W, int(max_branches)
    raise ValueError(f"max_branches must be None or an integer >= 1, got {max_branches!r}")


def generate_tree(
    species: str | SpeciesParams,
    seed: int,
    grid: tuple[int, int] = (32, 32),
    dtype: torch.dtype = torch.float32,
    max_branches: int | None = None,
) -> TreeBatch:
    """One random tree of a species (``B = 1``), the same for the same seed.

    Args:
        species: a preset name (see :func:`list_species`) or a :class:`SpeciesParams`.
        seed: integer ``>= 0`` for ``numpy.random.default_rng``.
        grid: ``(H, W)`` rings along each branch and points around each ring.
        dtype: floating dtype of ``points`` and ``s`` (built in float64).
        max_branches: cap of the branch count (default: the species'
            ``max_branches``); when a level would exceed it, its longest
            branches are kept.

    Returns:
        ``TreeBatch`` with ``points (1, N, H, W, 3)``, ``parent (1, N) int64``,
        ``s (1, N)`` and an all-true ``mask``; slots level by level (parents first).
    """
    params = get_species(species)
    _check_seed(seed)
    H, W, cap = check_options(params, grid, dtype, max_branches)
    rng = np.random.default_rng(int(seed))
    points, parent, s = grow(params, rng, (H, W), dtype, cap)
    if not np.isfinite(points).all():  # cannot happen with valid parameters; checked cheaply in numpy
        raise ValueError(f"species {params.name!r} with seed {seed} gave non-finite points; check its parameters")
    # valid by construction (one root, parents first, s in [0, 1]); the tests run the full validation
    return TreeBatch(
        torch.from_numpy(points).to(dtype)[None],
        torch.from_numpy(parent)[None],
        torch.from_numpy(s).to(dtype)[None],
        torch.ones((1, len(parent)), dtype=torch.bool),
        validate=False,
    )


def generate_trees(
    species: str | SpeciesParams,
    n: int,
    seed: int,
    grid: tuple[int, int] = (32, 32),
    dtype: torch.dtype = torch.float32,
    max_branches: int | None = None,
) -> TreeBatch:
    """``n`` random trees of a species, padded into one batch (``B = n``).

    Tree ``i`` is ``generate_tree(species, tree_seed(seed, i), ...)`` (padded
    with null slots to the largest tree), so it does not depend on ``n``.
    """
    if not isinstance(n, (int, np.integer)) or isinstance(n, bool) or n < 1:
        raise ValueError(f"n must be an integer >= 1, got {n!r}")
    params = get_species(species)
    _check_seed(seed)
    return TreeBatch.cat([
        generate_tree(params, tree_seed(seed, i), grid=grid, dtype=dtype, max_branches=max_branches) for i in range(n)
    ])
