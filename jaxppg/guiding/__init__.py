"""Path guiding state: the SD-tree (fixed-capacity arrays), its filtered recording and refinement.

Modules: ``directions`` (equal-area map), ``sdtree`` (layout, lookup, pdf, sample), ``splat``
(recording with filters), ``refine`` (refinement and build), ``inspect`` (npz, images, stats).
Cycle per iteration k (docs/algorithm.md §8.1; refinement and build §3)::

    from jaxppg.guiding.refine import build, refine
    tree = sdtree.new(bbox_min, bbox_max, SDTreeConfig(...))
    for k in iterations:
        tree, rstats = refine(tree, k, spp_per_pass, s_tree_threshold, d_tree_threshold)
        ... sdtree.pdf / sdtree.sample with the sampling trees, splat.record into the building trees ...
        tree = build(tree)
"""
from . import directions, inspect, refine, sdtree, splat
from .sdtree import SDTree, SDTreeConfig, leaf_index, new, pdf, sample, with_payload
from .splat import record

__all__ = ["directions", "inspect", "refine", "sdtree", "splat", "SDTree", "SDTreeConfig",
           "leaf_index", "new", "pdf", "sample", "with_payload", "record"]
