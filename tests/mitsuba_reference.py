"""Reference renders of the same XML files by Mitsuba 3 (``scalar_rgb``), the independent check."""
import numpy as np

# Scene parameters of the agreement tests: the small light seen directly covers part of one
# pixel at 32², a Bernoulli sample of radiance 500 whose noise alone puts the image mean's
# standard error near 2 % at 1024 spp; camera rays are neither guided nor light-sampled, so
# both renderers hide directly seen emitters there (that changes no path vertex, so the
# α tests that load scenes the same way are unaffected).
AGREEMENT_DEFAULTS = {"cornell-box-small-light": {"hide_emitters": "true"}}


def mitsuba_render(path, spp, chunks=8, **defaults):
    """Mean image and the variance of each pixel's mean, from ``chunks`` independent renders.

    ``defaults`` override the file's ``<default>`` parameters, as for ``jaxppg.load_scene``.
    """
    import mitsuba as mi
    mi.set_variant("scalar_rgb")
    scene = mi.load_file(str(path), **{k: str(v) for k, v in defaults.items()})
    per_chunk = spp // chunks
    images = np.stack([np.asarray(mi.render(scene, seed=seed, spp=per_chunk), np.float64)
                       for seed in range(chunks)])
    return images.mean(axis=0), images.var(axis=0, ddof=1) / chunks
