"""What every render returns, whichever the integrator and entry point (`jaxppg.render`,
`jaxppg.render.driver.render_path`, `jaxppg.guiding.integrator.render_ppg`)."""
from typing import Any, NamedTuple, Optional

import numpy as np


class RenderResult(NamedTuple):
    """A finished (or interrupted) render.

    ``variance`` estimates the variance of each pixel's value: its samples' variance over
    their number for ``path``, the inverse-variance combination's for ``ppg``. ``tree`` and
    ``alpha`` are the guided integrator's: the SD-tree of its last build and α, the BSDF's
    selection probability, per spatial node of that tree (None for ``path``)."""
    image: np.ndarray                  # [H, W, 3] float32
    variance: np.ndarray               # [H, W, 3] float32
    stats: dict                        # the stats JSON (README.md, "Rendering")
    tree: Optional[Any] = None         # `jaxppg.guiding.sdtree.SDTree`
    alpha: Optional[np.ndarray] = None  # [nodes] float32
