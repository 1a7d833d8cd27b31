"""Parameters of a phantom subject and of its synthetic scan."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from ..config import from_mapping

__all__ = ["PhantomParams", "ScanParams", "REGIONS", "FAT_PATTERNS", "CONTRASTS"]

FAT_PATTERNS = ("android", "gynoid", "uniform")
CONTRASTS = ("t1", "dixon", "ct", "t2fs")
#: Field-of-view presets: superior-inferior extent as fractions of body height (0 = soles).
REGIONS = {
    "whole": (0.0, 1.0),
    "trunk": (0.44, 0.83),
    "thorax": (0.64, 0.83),
    "abdomen": (0.55, 0.70),
    "pelvis": (0.44, 0.60),
    "lumbar": (0.56, 0.67),
    "thighs": (0.27, 0.56),
    "head": (0.85, 1.0),
}


def _from_dict(cls, values: dict, what: str):
    """``cls`` from a mapping, checked and converted like a config section (a ``ValueError``
    naming the unknown key or the wrong value)."""
    return from_mapping(cls, values, source="parameters", where=what)


def _check_range(name, value, lo, hi):
    if not (np.isfinite(value) and lo <= value <= hi):
        raise ValueError(f"{name} must be in [{lo}, {hi}], got {value!r}")


def _as_triple(name, value, *, positive=False):
    try:
        out = tuple(float(v) for v in np.broadcast_to(np.asarray(value, float), (3,)))
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number or three numbers, got {value!r}") from None
    if not all(np.isfinite(out)) or (positive and min(out) <= 0):
        raise ValueError(f"{name} must be {'positive ' if positive else ''}finite, got {value!r}")
    return out


@dataclass(frozen=True)
class PhantomParams:
    """Who the phantom subject is. The defaults are the lean reference subject.

    Parameters
    ----------
    height_mm : float
        Standing height. The skeleton and the organs scale with it (rule R3: they do not scale
        with fat).
    girth, depth : float
        Left-right and antero-posterior size of the lean (muscle) envelope, relative to the
        reference; 1.1 is a more muscular trunk.
    frame : float
        Breadth of the skeleton (bones' left-right and antero-posterior size), relative.
    fat_mm : float
        Subcutaneous fat thickness everywhere (baseline), mm.
    fat_pattern : {"android", "gynoid", "uniform"}
        Where extra fat goes: android = belly, flanks, upper back and nape; gynoid = hips,
        buttocks and thighs.
    fat_pattern_mm : float
        Extra thickness at the pattern's peaks, mm.
    visceral_fat : float
        Share of the abdominal cavity (around the bowel, the kidneys and the mesentery) that is
        fat, in [0, 0.6].
    skin_mm : float
        Skin thickness (epidermis + dermis), mm.
    asymmetry : float
        Mild left-right asymmetry in [-0.1, 0.1]: positive makes the subject's right side
        fatter and its right limbs a little longer and wider.
    arms : bool
        Whether the body has arms (at the sides, slightly abducted).
    arm_abduction_deg : float
        Angle of the arms away from the trunk.
    rotation_deg, shift_mm : three floats
        Pose of the body in the scanner: rotation about the RAS x, y, z axes and translation of
        the body's centre (the top of L4, between the iliac crests) from the world origin.
    """

    height_mm: float = 1750.0
    girth: float = 1.0
    depth: float = 1.0
    frame: float = 1.0
    fat_mm: float = 3.0
    fat_pattern: str = "android"
    fat_pattern_mm: float = 0.0
    visceral_fat: float = 0.12
    skin_mm: float = 2.0
    asymmetry: float = 0.0
    arms: bool = True
    arm_abduction_deg: float = 10.0
    rotation_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)
    shift_mm: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self):
        _check_range("height_mm", self.height_mm, 500.0, 2300.0)
        _check_range("girth", self.girth, 0.8, 1.5)
        _check_range("depth", self.depth, 0.8, 1.5)
        _check_range("frame", self.frame, 0.85, 1.2)
        _check_range("fat_mm", self.fat_mm, 0.0, 60.0)
        _check_range("fat_pattern_mm", self.fat_pattern_mm, 0.0, 80.0)
        _check_range("visceral_fat", self.visceral_fat, 0.0, 0.6)
        _check_range("skin_mm", self.skin_mm, 0.5, 5.0)
        _check_range("asymmetry", self.asymmetry, -0.1, 0.1)
        _check_range("arm_abduction_deg", self.arm_abduction_deg, 0.0, 45.0)
        if self.fat_pattern not in FAT_PATTERNS:
            raise ValueError(f"fat_pattern must be one of {FAT_PATTERNS}, got {self.fat_pattern!r}")
        if not isinstance(self.arms, (bool, np.bool_)):
            raise ValueError(f"arms must be true or false, got {self.arms!r}")
        rot = _as_triple("rotation_deg", self.rotation_deg)
        if max(abs(r) for r in rot) > 45:
            raise ValueError(f"rotation_deg must be within +-45 degrees, got {rot}")
        object.__setattr__(self, "rotation_deg", rot)
        object.__setattr__(self, "shift_mm", _as_triple("shift_mm", self.shift_mm))

    @classmethod
    def preset(cls, name: str, **overrides) -> "PhantomParams":
        """Named subjects: ``lean`` (the reference), ``android``, ``gynoid``, ``athletic``,
        ``obese``, ``child``."""
        presets = {
            "lean": {},
            "android": dict(fat_mm=8.0, fat_pattern="android", fat_pattern_mm=22.0, girth=1.05,
                            depth=1.05, visceral_fat=0.3),
            "gynoid": dict(height_mm=1650.0, fat_mm=9.0, fat_pattern="gynoid",
                           fat_pattern_mm=20.0, frame=0.93, girth=0.95, visceral_fat=0.15),
            "athletic": dict(height_mm=1850.0, girth=1.12, depth=1.08, frame=1.05, fat_mm=3.0),
            "obese": dict(fat_mm=16.0, fat_pattern="android", fat_pattern_mm=35.0, girth=1.1,
                          depth=1.15, arm_abduction_deg=16.0, visceral_fat=0.4),
            "child": dict(height_mm=1000.0, fat_mm=5.0, fat_pattern="uniform", frame=0.95),
        }
        if name not in presets:
            raise ValueError(f"unknown preset {name!r}; choose from {sorted(presets)}")
        return cls.from_dict({**presets[name], **overrides})

    @classmethod
    def random(cls, rng: np.random.Generator, **overrides) -> "PhantomParams":
        """A plausible random adult: height, envelope, fat amount and pattern, asymmetry, pose."""
        pattern = str(rng.choice(["android", "gynoid", "uniform"], p=[0.45, 0.4, 0.15]))
        values = dict(
            height_mm=float(np.clip(rng.normal(1720, 80), 1500, 1950)),
            girth=float(np.clip(rng.normal(1.0, 0.06), 0.85, 1.25)),
            depth=float(np.clip(rng.normal(1.0, 0.06), 0.85, 1.25)),
            frame=float(np.clip(rng.normal(1.0, 0.04), 0.9, 1.1)),
            fat_mm=float(np.clip(rng.gamma(3.0, 2.5), 1.0, 25.0)),
            fat_pattern=pattern,
            fat_pattern_mm=float(np.clip(rng.gamma(2.0, 6.0), 0.0, 45.0)),
            visceral_fat=float(np.clip(rng.normal(0.18, 0.08), 0.03, 0.5)),
            asymmetry=float(np.clip(rng.normal(0, 0.03), -0.08, 0.08)),
            rotation_deg=tuple(float(v) for v in rng.normal(0, [2.0, 2.0, 3.0])),
            shift_mm=tuple(float(v) for v in rng.normal(0, [8.0, 8.0, 10.0])),
        )
        return cls.from_dict({**values, **overrides})

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, values: dict) -> "PhantomParams":
        return _from_dict(cls, values, "phantom")


@dataclass(frozen=True)
class ScanParams:
    """How the phantom is scanned.

    Parameters
    ----------
    contrast : {"t1", "dixon", "ct", "t2fs"}
        ``t1``: fat-bright T1-weighted MRI (Rician noise, smooth bias field); ``dixon``: fat and
        water images; ``ct``: Hounsfield units (Gaussian noise, a scanner table under the back);
        ``t2fs``: fat-suppressed T2 (fat dark, fluid bright; noise and bias as T1).
    shape : three ints
        Grid size (i, j, k).
    spacing_mm : three floats or None
        Voxel size. ``None`` fits the ``region`` into ``shape`` (square in-plane voxels).
    region : str
        Field of view, one of :data:`REGIONS`; the grid is centred on it.
    axcodes : str
        Direction of the voxel axes (``"RAS"``, ``"LPS"``, ``"LAS"``...); k is the slice axis.
    noise : float
        Noise standard deviation: a fraction of the fat signal (MRI), or HU / 100 (CT).
    bias : float
        Amplitude of the multiplicative bias field (MRI), e.g. 0.2 for +-20 %.
    seed : int
        Seeds the noise, the bias field and the tissue texture.
    """

    contrast: str = "t1"
    shape: tuple[int, int, int] = (128, 128, 160)
    spacing_mm: tuple[float, float, float] | None = None
    region: str = "trunk"
    axcodes: str = "RAS"
    noise: float = 0.02
    bias: float = 0.2
    seed: int = 0

    def __post_init__(self):
        if self.contrast not in CONTRASTS:
            raise ValueError(f"contrast must be one of {CONTRASTS}, got {self.contrast!r}")
        try:
            shape = tuple(int(n) for n in self.shape)
        except (TypeError, ValueError):
            raise ValueError(f"shape must be three integers, got {self.shape!r}") from None
        if len(shape) != 3 or min(shape) < 2 or np.prod(shape, dtype=float) > 1.2e9:
            raise ValueError(f"shape must be three integers >= 2 (at most 1.2e9 voxels), "
                             f"got {self.shape!r}")
        object.__setattr__(self, "shape", shape)
        if self.spacing_mm is not None:
            object.__setattr__(self, "spacing_mm",
                               _as_triple("spacing_mm", self.spacing_mm, positive=True))
        if self.region not in REGIONS:
            raise ValueError(f"region must be one of {sorted(REGIONS)}, got {self.region!r}")
        codes = str(self.axcodes).upper()
        axes = {"R": 0, "L": 0, "A": 1, "P": 1, "S": 2, "I": 2}
        if len(codes) != 3 or any(c not in axes for c in codes) or \
                len({axes[c] for c in codes}) != 3:
            raise ValueError(f"axcodes must be three codes like 'RAS' or 'LPS', got "
                             f"{self.axcodes!r}")
        object.__setattr__(self, "axcodes", codes)
        _check_range("noise", self.noise, 0.0, 1.0)
        _check_range("bias", self.bias, 0.0, 0.8)
        if not isinstance(self.seed, (int, np.integer)) or self.seed < 0:
            raise ValueError(f"seed must be a non-negative integer, got {self.seed!r}")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, values: dict) -> "ScanParams":
        return _from_dict(cls, values, "scan")

