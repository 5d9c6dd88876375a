"""The tables of `jaxppg.scene.spectra` read from an installed Mitsuba 3 (``scalar_rgb``).

The CIE 1931 2° colour-matching functions x̄, ȳ, z̄ and the CIE D65 illuminant (relative
power, 100 at 560 nm) at 5 nm steps from 360 to 830 nm, as Mitsuba holds them (float32), and
its normalisations: ``mitsuba.cie1931_xyz`` at a table wavelength is the table entry itself,
and ``mitsuba.cie_d65`` there is the entry times ``MI_CIE_D65_NORMALIZATION``, from which the
published entry (at most four decimals) is recovered and checked. Print the table, in the
module's form::

    .venv/bin/python tests/cie_table.py
"""
import numpy as np

WAVELENGTHS = np.arange(360, 831, 5)       # the tables' 95 wavelengths, in nm


def mitsuba_cie_tables():
    """``(xyz [95, 3], d65 [95], y_normalization, d65_normalization)`` as Mitsuba 3 holds
    them."""
    import mitsuba as mi
    mi.set_variant("scalar_rgb")
    xyz = np.array([list(mi.cie1931_xyz(float(w))) for w in WAVELENGTHS], np.float32)
    scaled = np.array([mi.cie_d65(float(w)) for w in WAVELENGTHS], np.float32)
    d65 = np.round(scaled / np.float32(mi.MI_CIE_D65_NORMALIZATION), 4).astype(np.float32)
    assert np.array_equal(d65 * np.float32(mi.MI_CIE_D65_NORMALIZATION), scaled)
    return xyz, d65, mi.MI_CIE_Y_NORMALIZATION, mi.MI_CIE_D65_NORMALIZATION


def _rows(values, per_row):
    text = [", ".join(str(np.float32(v)) for v in values[i:i + per_row])
            for i in range(0, len(values), per_row)]
    return "\n".join(f"    {row}," for row in text)


if __name__ == "__main__":
    xyz, d65, y_normalization, d65_normalization = mitsuba_cie_tables()
    print(f"Y_NORMALIZATION = {y_normalization!r}")
    print(f"D65_NORMALIZATION = {d65_normalization!r}")
    print("CIE1931_XYZ = np.array([")
    print("\n".join(f"    ({', '.join(str(c) for c in row)}),    # {w} nm"
                    for w, row in zip(WAVELENGTHS, xyz)))
    print("], np.float32)")
    print("CIE_D65 = np.array([")
    print(_rows(d65, 8))
    print("], np.float32)")
