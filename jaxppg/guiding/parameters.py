"""The guided integrator's parameters, by the reference implementation's names
(docs/algorithm.md §11).

Values come, in increasing priority, from the preset (`paper` or `improved`, default
`improved`), the scene's ``<integrator type="guided_path">`` block, and ``--set NAME=VALUE``.

| reference name             | options                                | paper      | improved   |
|----------------------------|----------------------------------------|------------|------------|
| `sampleCombination`        | discard, automatic, inversevar         | automatic  | inversevar |
| `spatialFilter`            | nearest, stochastic, box               | nearest    | stochastic |
| `directionalFilter`        | nearest, stochastic, box               | nearest    | box        |
| `bsdfSamplingFractionLoss` | none (fixed α), kl, var                | none       | kl         |
| `bsdfSamplingFraction`     | α when the loss is none, in [0, 1]     | 0.5        | 0.5        |
| `sTreeThreshold`           | c of the split rule c·sqrt(2^k·spp/4)  | 12000      | 4000       |
| `dTreeThreshold`           | ρ, energy fraction that subdivides     | 0.01       | 0.01       |
| `sppPerPass`               | samples per pixel of one pass          | 4          | 1          |
| `maxRecordedVertices`      | vertices per path kept for training    | max_depth − 1, or 16 when unbounded |
"""
from dataclasses import dataclass, fields, replace

from ..errors import JaxppgError
from .alpha import LOSSES
from .combine import COMBINATIONS
from .splat import FILTERS

CHOICES = {
    "sample_combination": COMBINATIONS,
    "spatial_filter": FILTERS,
    "directional_filter": FILTERS,
    "bsdf_sampling_fraction_loss": LOSSES,
}
REFERENCE_NAMES = {
    "sampleCombination": "sample_combination", "spatialFilter": "spatial_filter",
    "directionalFilter": "directional_filter", "bsdfSamplingFractionLoss": "bsdf_sampling_fraction_loss",
    "bsdfSamplingFraction": "bsdf_sampling_fraction", "sTreeThreshold": "s_tree_threshold",
    "dTreeThreshold": "d_tree_threshold", "sppPerPass": "spp_per_pass",
    "maxRecordedVertices": "max_recorded_vertices",
}
# Parameters of the reference's XML block that are the path integrator's or the budget's.
PATH_NAMES = {"maxDepth": "max_depth", "rrDepth": "rr_depth", "max_depth": "max_depth",
              "rr_depth": "rr_depth", "hide_emitters": "hide_emitters"}
BUDGET_NAMES = ("budget", "budgetType", "nee")


@dataclass(frozen=True)
class GuidingParameters:
    """Static (hashable) settings of the guided integrator; see the module table."""
    sample_combination: str = "inversevar"
    spatial_filter: str = "stochastic"
    directional_filter: str = "box"
    bsdf_sampling_fraction_loss: str = "kl"
    bsdf_sampling_fraction: float = 0.5
    s_tree_threshold: float = 4000.0
    d_tree_threshold: float = 0.01
    spp_per_pass: int = 1
    max_recorded_vertices: int = 0      # 0: from max_depth


PRESETS = {
    "improved": GuidingParameters(),
    "paper": GuidingParameters(sample_combination="automatic", spatial_filter="nearest",
                               directional_filter="nearest", bsdf_sampling_fraction_loss="none",
                               s_tree_threshold=12000.0, spp_per_pass=4),
}


def _convert(name, field_name, value):
    kind = {f.name: f.type for f in fields(GuidingParameters)}[field_name]
    try:
        if kind in ("int", int):
            converted = int(value)
        elif kind in ("float", float):
            converted = float(value)
        else:
            converted = str(value)
    except (TypeError, ValueError):
        raise JaxppgError(f"{name}={value!r}: expected a {kind if isinstance(kind, str) else kind.__name__}") from None
    if field_name in CHOICES and converted not in CHOICES[field_name]:
        raise JaxppgError(f"{name}={value!r}: choose one of {', '.join(CHOICES[field_name])}")
    if field_name == "bsdf_sampling_fraction" and not 0.0 <= converted <= 1.0:
        raise JaxppgError(f"{name}={value}: must lie in [0, 1]")
    if field_name in ("s_tree_threshold", "d_tree_threshold", "spp_per_pass") and not converted > 0:
        raise JaxppgError(f"{name}={value}: must be positive")
    if field_name == "max_recorded_vertices" and converted < 0:
        raise JaxppgError(f"{name}={value}: must be ≥ 0")
    return converted


def resolve(preset=None, *layers) -> GuidingParameters:
    """Parameters from a preset name and dicts of reference-named values (later ones win).

    Names that belong to the path integrator or the budget are skipped here."""
    if preset is not None and preset not in PRESETS:
        raise JaxppgError(f"preset {preset!r}: choose one of {', '.join(PRESETS)}")
    params = PRESETS[preset or "improved"]
    for layer in layers:
        for name, value in (layer or {}).items():
            if name in PATH_NAMES or name in BUDGET_NAMES:
                continue
            if name not in REFERENCE_NAMES:
                known = ", ".join(sorted(REFERENCE_NAMES))
                raise JaxppgError(f"{name}: not a guided-integrator parameter (known: {known})")
            params = replace(params, **{REFERENCE_NAMES[name]: _convert(name, REFERENCE_NAMES[name], value)})
    return params
