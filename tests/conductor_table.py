"""The table of `jaxppg.render.conductors` read from an installed Mitsuba 3 (``scalar_rgb``).

Every name with measured data in Mitsuba's ``data/ior`` folder (``<name>.eta.spd`` and
``<name>.k.spd``) is loaded as ``conductor`` with ``material=<name>``; the RGB eta and k of
the loaded plugin (`mitsuba.traverse`) are its RGB-mode conversion of the spectra. Print the
table, in the module's form::

    .venv/bin/python tests/conductor_table.py
"""
from pathlib import Path

import numpy as np


def mitsuba_conductor_table():
    """``{name: ((eta_r, eta_g, eta_b), (k_r, k_g, k_b))}`` as Mitsuba 3 loads them, each
    number the shortest decimal of its float32."""
    import mitsuba as mi
    mi.set_variant("scalar_rgb")
    mi.set_log_level(mi.LogLevel.Error)     # the conversion warns where it clamps to 0
    folder = Path(mi.__file__).parent / "data" / "ior"
    names = sorted(p.name[:-len(".eta.spd")] for p in folder.glob("*.eta.spd"))
    table = {}
    for name in names:
        params = mi.traverse(mi.load_dict({"type": "conductor", "material": name}))
        table[name] = tuple(tuple(float(str(np.float32(c))) for c in params[key])
                            for key in ("eta.value", "k.value"))
    return table


def _rgb(values):
    return "(" + ", ".join(str(np.float32(v)) for v in values) + ")"


if __name__ == "__main__":
    print("CONDUCTORS = {")
    for name, (eta, k) in mitsuba_conductor_table().items():
        print(f'    "{name}": ({_rgb(eta)}, {_rgb(k)}),')
    print("}")
