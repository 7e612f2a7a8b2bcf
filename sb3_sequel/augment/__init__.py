"""Semi-supervised augmentation of the reward training: SURF's pseudo-labels and temporal crops, SEQUEL's synthesis.

The parts are imported when first used: :mod:`sb3_sequel.augment.registry` (what the CLI and the config read) needs
no torch.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from sb3_sequel._lazy import lazy_getattr

_PUBLIC = {
    name: f"sb3_sequel.augment.{module}"
    for name, module in (
        ("PseudoLabeler", "pseudo_label"),
        ("SynthesizedPool", "latent_interpolation"),
        ("TemporalCrop", "temporal_crop"),
        ("pseudo_labels", "pseudo_label"),
        ("steps_to_keep", "latent_interpolation"),
        ("synthesize", "latent_interpolation"),
        ("uniform_pool", "pseudo_label"),
        ("zeta_schedule", "latent_interpolation"),
    )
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


__getattr__ = lazy_getattr(__name__, _PUBLIC, globals())
