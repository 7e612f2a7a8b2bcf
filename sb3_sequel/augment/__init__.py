"""Semi-supervised augmentation of the reward training: SURF's pseudo-labels and temporal crops, SEQUEL's synthesis.

The parts are imported when first used: :mod:`sb3_sequel.augment.registry` (what the CLI and the config read) needs
no torch.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

_PUBLIC = {
    "PseudoLabeler": "pseudo_label",
    "SynthesizedPool": "latent_interpolation",
    "TemporalCrop": "temporal_crop",
    "pseudo_labels": "pseudo_label",
    "steps_to_keep": "latent_interpolation",
    "synthesize": "latent_interpolation",
    "uniform_pool": "pseudo_label",
    "zeta_schedule": "latent_interpolation",
}

__all__ = [
    "PseudoLabeler",
    "SynthesizedPool",
    "TemporalCrop",
    "pseudo_labels",
    "steps_to_keep",
    "synthesize",
    "uniform_pool",
    "zeta_schedule",
]

if TYPE_CHECKING:
    from sb3_sequel.augment.latent_interpolation import SynthesizedPool, steps_to_keep, synthesize, zeta_schedule
    from sb3_sequel.augment.pseudo_label import PseudoLabeler, pseudo_labels, uniform_pool
    from sb3_sequel.augment.temporal_crop import TemporalCrop


def __getattr__(name: str) -> Any:
    module = _PUBLIC.get(name)
    if module is None:
        raise AttributeError(f"module 'sb3_sequel.augment' has no attribute {name!r}")
    value = getattr(importlib.import_module(f"sb3_sequel.augment.{module}"), name)
    globals()[name] = value
    return value
