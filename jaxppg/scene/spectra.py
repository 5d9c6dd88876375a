"""Spectra given as wavelength:value lists, converted to RGB as Mitsuba 3's RGB variants do.

A ``<spectrum value="400:0.1, 500:0.4, 600:0.6">`` (or ``filename="x.spd"``, one
``wavelength value`` pair a line) holds samples (λ_i, v_i), λ strictly increasing, at least
two. Mitsuba 3's RGB variants turn it into one linear sRGB colour when the scene loads
(:func:`srgb`): with v(λ) the linear interpolant of the samples, zero outside [λ_0, λ_n],
and the CIE 1931 x̄ȳz̄ and D65 tables linearly interpolated from their 5 nm steps,

    XYZ = (470 / 1000) · k_Y · Σ_{j=0}^{999} xyz(w_j) · v(w_j) · D(w_j),
    w_j = 360 + 470 · j / 999 nm,        rgb = M_XYZ→sRGB · XYZ,

where k_Y = 1 / 106.75 makes a unit spectrum's luminance Y about 1 and D is the D65
illuminant normalised to luminance 1 for a reflectance (so that a flat reflectance of 1 is
white) and D = 1 for an emitter. A reflectance's colour is then clipped to [0, 1]; an
emitter's, and that of a parameter Mitsuba reads unbounded (a conductor's ``eta`` and ``k``),
only loses its negative channels. A ``<spectrum>`` of one value is a uniform spectrum instead,
a float (`xml.spectrum_value`; an emitter's colour is `description`'s).

:class:`SampledSpectrum` is the parsed value a scene parameter holds: as a tuple, the colour
of the parameter it gives; :meth:`SampledSpectrum.emitted` is an emitter's reading.
`tests/cie_table.py` prints the tables below from an installed Mitsuba 3 (CIE's published
data, in float32 as Mitsuba holds them); `tests/test_spectra.py` compares the conversion
with Mitsuba's.
"""
import re

import numpy as np

CIE_MIN, CIE_MAX = 360.0, 830.0     # nm, the range of the tables and of the integration
INTEGRATION_STEPS = 1000
# parameters that Mitsuba 3's plugins (of those jaxppg reads) take unbounded, not clipped to 1
UNBOUNDED_PARAMETERS = ("eta", "k")
# XYZ → linear sRGB (IEC 61966-2-1), held in float32 as Mitsuba 3 holds it
XYZ_TO_SRGB = np.array([[3.240479, -1.537150, -0.498535],
                        [-0.969256, 1.875991, 0.041556],
                        [0.055648, -0.204043, 1.057311]], np.float32).astype(np.float64)
# The tables (printed by tests/cie_table.py): x̄ ȳ z̄ and D65 at 360, 365, ..., 830 nm,
# and the normalisations of ȳ and of D65 to luminance 1.
Y_NORMALIZATION = 0.009367658735689113
D65_NORMALIZATION = 0.010101273599490354
CIE1931_XYZ = np.array([
    (0.0001299, 3.917e-06, 0.0006061),    # 360 nm
    (0.0002321, 6.965e-06, 0.001086),    # 365 nm
    (0.0004149, 1.239e-05, 0.001946),    # 370 nm
    (0.0007416, 2.202e-05, 0.003486),    # 375 nm
    (0.001368, 3.9e-05, 0.006450001),    # 380 nm
    (0.002236, 6.4e-05, 0.01054999),    # 385 nm
    (0.004243, 0.00012, 0.02005001),    # 390 nm
    (0.00765, 0.000217, 0.03621),    # 395 nm
    (0.01431, 0.000396, 0.06785001),    # 400 nm
    (0.02319, 0.00064, 0.1102),    # 405 nm
    (0.04351, 0.00121, 0.2074),    # 410 nm
    (0.07763, 0.00218, 0.3713),    # 415 nm
    (0.13438, 0.004, 0.6456),    # 420 nm
    (0.21477, 0.0073, 1.0390501),    # 425 nm
    (0.2839, 0.0116, 1.3856),    # 430 nm
    (0.3285, 0.01684, 1.62296),    # 435 nm
    (0.34828, 0.023, 1.74706),    # 440 nm
    (0.34806, 0.0298, 1.7826),    # 445 nm
    (0.3362, 0.038, 1.77211),    # 450 nm
    (0.3187, 0.048, 1.7441),    # 455 nm
    (0.2908, 0.06, 1.6692),    # 460 nm
    (0.2511, 0.0739, 1.5281),    # 465 nm
    (0.19536, 0.09098, 1.28764),    # 470 nm
    (0.1421, 0.1126, 1.0419),    # 475 nm
    (0.09564, 0.13902, 0.8129501),    # 480 nm
    (0.05795001, 0.1693, 0.6162),    # 485 nm
    (0.03201, 0.20802, 0.46518),    # 490 nm
    (0.0147, 0.2586, 0.3533),    # 495 nm
    (0.0049, 0.323, 0.272),    # 500 nm
    (0.0024, 0.4073, 0.2123),    # 505 nm
    (0.0093, 0.503, 0.1582),    # 510 nm
    (0.0291, 0.6082, 0.1117),    # 515 nm
    (0.06327, 0.71, 0.07824999),    # 520 nm
    (0.1096, 0.7932, 0.05725001),    # 525 nm
    (0.1655, 0.862, 0.04216),    # 530 nm
    (0.2257499, 0.9148501, 0.02984),    # 535 nm
    (0.2904, 0.954, 0.0203),    # 540 nm
    (0.3597, 0.9803, 0.0134),    # 545 nm
    (0.4334499, 0.9949501, 0.008749999),    # 550 nm
    (0.5120501, 1.0, 0.005749999),    # 555 nm
    (0.5945, 0.995, 0.0039),    # 560 nm
    (0.6784, 0.9786, 0.002749999),    # 565 nm
    (0.7621, 0.952, 0.0021),    # 570 nm
    (0.8425, 0.9154, 0.0018),    # 575 nm
    (0.9163, 0.87, 0.001650001),    # 580 nm
    (0.9786, 0.8163, 0.0014),    # 585 nm
    (1.0263, 0.757, 0.0011),    # 590 nm
    (1.0567, 0.6949, 0.001),    # 595 nm
    (1.0622, 0.631, 0.0008),    # 600 nm
    (1.0456, 0.5668, 0.0006),    # 605 nm
    (1.0026, 0.503, 0.00034),    # 610 nm
    (0.9384, 0.4412, 0.00024),    # 615 nm
    (0.8544499, 0.381, 0.00019),    # 620 nm
    (0.7514, 0.321, 1e-04),    # 625 nm
    (0.6424, 0.265, 4.999999e-05),    # 630 nm
    (0.5419, 0.217, 3e-05),    # 635 nm
    (0.4479, 0.175, 2e-05),    # 640 nm
    (0.3608, 0.1382, 1e-05),    # 645 nm
    (0.2835, 0.107, 0.0),    # 650 nm
    (0.2187, 0.0816, 0.0),    # 655 nm
    (0.1649, 0.061, 0.0),    # 660 nm
    (0.1212, 0.04458, 0.0),    # 665 nm
    (0.0874, 0.032, 0.0),    # 670 nm
    (0.0636, 0.0232, 0.0),    # 675 nm
    (0.04677, 0.017, 0.0),    # 680 nm
    (0.0329, 0.01192, 0.0),    # 685 nm
    (0.0227, 0.00821, 0.0),    # 690 nm
    (0.01584, 0.005723, 0.0),    # 695 nm
    (0.01135916, 0.004102, 0.0),    # 700 nm
    (0.008110916, 0.002929, 0.0),    # 705 nm
    (0.005790346, 0.002091, 0.0),    # 710 nm
    (0.004109457, 0.001484, 0.0),    # 715 nm
    (0.002899327, 0.001047, 0.0),    # 720 nm
    (0.00204919, 0.00074, 0.0),    # 725 nm
    (0.001439971, 0.00052, 0.0),    # 730 nm
    (0.0009999493, 0.0003611, 0.0),    # 735 nm
    (0.0006900786, 0.0002492, 0.0),    # 740 nm
    (0.0004760213, 0.0001719, 0.0),    # 745 nm
    (0.0003323011, 0.00012, 0.0),    # 750 nm
    (0.0002348261, 8.48e-05, 0.0),    # 755 nm
    (0.0001661505, 6e-05, 0.0),    # 760 nm
    (0.000117413, 4.24e-05, 0.0),    # 765 nm
    (8.307527e-05, 3e-05, 0.0),    # 770 nm
    (5.870652e-05, 2.12e-05, 0.0),    # 775 nm
    (4.150994e-05, 1.499e-05, 0.0),    # 780 nm
    (2.935326e-05, 1.06e-05, 0.0),    # 785 nm
    (2.067383e-05, 7.4657e-06, 0.0),    # 790 nm
    (1.455977e-05, 5.2578e-06, 0.0),    # 795 nm
    (1.025398e-05, 3.7029e-06, 0.0),    # 800 nm
    (7.221456e-06, 2.6078e-06, 0.0),    # 805 nm
    (5.085868e-06, 1.8366e-06, 0.0),    # 810 nm
    (3.581652e-06, 1.2934e-06, 0.0),    # 815 nm
    (2.522525e-06, 9.1093e-07, 0.0),    # 820 nm
    (1.776509e-06, 6.4153e-07, 0.0),    # 825 nm
    (1.251141e-06, 4.5181e-07, 0.0),    # 830 nm
], np.float32)
CIE_D65 = np.array([
    46.6383, 49.3637, 52.0891, 51.0323, 49.9755, 52.3118, 54.6482, 68.7015,
    82.7549, 87.1204, 91.486, 92.4589, 93.4318, 90.057, 86.6823, 95.7736,
    104.865, 110.936, 117.008, 117.41, 117.812, 116.336, 114.861, 115.392,
    115.923, 112.367, 108.811, 109.082, 109.354, 108.578, 107.802, 106.296,
    104.79, 106.239, 107.689, 106.047, 104.405, 104.225, 104.046, 102.023,
    100.0, 98.1671, 96.3342, 96.0611, 95.788, 92.2368, 88.6856, 89.3459,
    90.0062, 89.8026, 89.5991, 88.6489, 87.6987, 85.4936, 83.2886, 83.4939,
    83.6992, 81.863, 80.0268, 80.1207, 80.2146, 81.2462, 82.2778, 80.281,
    78.2842, 74.0027, 69.7213, 70.6652, 71.6091, 72.979, 74.349, 67.9765,
    61.604, 65.7448, 69.8856, 72.4863, 75.087, 69.3398, 63.5927, 55.0054,
    46.4182, 56.6118, 66.8054, 65.0941, 63.3828, 63.8434, 64.304, 61.8779,
    59.4519, 55.7054, 51.959, 54.6998, 57.4406, 58.8765, 60.3125,
], np.float32)


def _interpolate(table, wavelengths):
    """A table of 5 nm steps from `CIE_MIN` to `CIE_MAX` (first axis) linearly interpolated
    at ``wavelengths`` (inside that range)."""
    t = (wavelengths - CIE_MIN) * ((len(table) - 1) / (CIE_MAX - CIE_MIN))
    i0 = np.clip(t.astype(np.int64), 0, len(table) - 2)
    w1 = (t - i0).reshape((-1,) + (1,) * (table.ndim - 1))
    return (1 - w1) * table[i0].astype(np.float64) + w1 * table[i0 + 1].astype(np.float64)


def check_samples(wavelengths, values):
    """Mitsuba 3's conditions on a sampled spectrum: at least two samples, the wavelengths
    strictly increasing; a ``ValueError`` otherwise."""
    if len(wavelengths) < 2:
        raise ValueError(f"a spectrum needs at least two wavelength:value samples, got "
                         f"{len(wavelengths)}")
    for before, after in zip(wavelengths, wavelengths[1:]):
        if not after > before:
            raise ValueError(f"the wavelengths must increase, but {after:g} follows {before:g}")


def srgb(wavelengths, values, *, emitter=False, unbounded=False) -> np.ndarray:
    """The linear sRGB colour [3] (float64) of the spectrum sampled at ``wavelengths`` (nm,
    increasing) with ``values``, as Mitsuba 3's RGB variants read it for an emitter, for an
    unbounded parameter or, by default, for a reflectance (see the module docstring)."""
    lam = np.asarray(wavelengths, np.float64)
    v = np.asarray(values, np.float64)
    w = CIE_MIN + (np.arange(INTEGRATION_STEPS) / (INTEGRATION_STEPS - 1)) * (CIE_MAX - CIE_MIN)
    w = w[(w >= lam[0]) & (w <= lam[-1])]
    i = np.clip(np.searchsorted(lam, w, side="right") - 1, 0, len(lam) - 2)
    w0, w1 = lam[i], lam[i + 1]
    value = ((w - w1) * v[i] + (w0 - w) * v[i + 1]) / (w0 - w1)
    if not emitter:
        value = value * _interpolate(CIE_D65, w) * D65_NORMALIZATION
    xyz = (_interpolate(CIE1931_XYZ, w) * value[:, None]).sum(axis=0)
    xyz *= (CIE_MAX - CIE_MIN) * Y_NORMALIZATION / INTEGRATION_STEPS
    rgb = XYZ_TO_SRGB @ xyz
    return np.maximum(rgb, 0.0) if emitter or unbounded else np.clip(rgb, 0.0, 1.0)


_SPD_NUMBER = re.compile(r"[ \t]*\+?(-?(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?)", re.ASCII)


def read_spd(path) -> tuple:
    """``(wavelengths, values)`` of a spectrum file as Mitsuba 3 reads it, each number as
    written (text): per line a wavelength and a value separated by spaces or tabs, anything
    after them ignored; lines that start with ``#`` and empty lines skipped. A line without
    the two numbers is a ``ValueError`` naming it."""
    wavelengths, values = [], []
    with open(path, encoding="utf-8", errors="replace", newline="") as f:
        for number, line in enumerate(f.read().split("\n"), 1):
            if line[:1] in ("#", "\r", ""):
                continue
            rest = line
            for what, numbers in (("wavelength", wavelengths), ("value", values)):
                match = _SPD_NUMBER.match(rest)
                if not match:
                    raise ValueError(f"line {number}: could not read a {what} in "
                                     f"\"{line.rstrip()}\"")
                numbers.append(match[1])
                rest = rest[match.end():]
    return wavelengths, values


class SampledSpectrum(tuple):
    """A sampled spectrum as a parameter's value: the tuple is its (r, g, b) as Mitsuba 3 reads
    the parameter (``unbounded`` or, by default, as a reflectance); the samples stay for
    :meth:`emitted`."""

    def __new__(cls, wavelengths, values, unbounded=False):
        check_samples(wavelengths, values)
        rgb = super().__new__(cls, srgb(wavelengths, values, unbounded=unbounded).tolist())
        rgb.wavelengths, rgb.values = tuple(wavelengths), tuple(values)
        return rgb

    def emitted(self) -> np.ndarray:
        """The colour [3] as an emitter's radiance, intensity or irradiance."""
        return srgb(self.wavelengths, self.values, emitter=True)
