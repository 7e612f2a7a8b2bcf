"""Semi-supervised augmentation of the reward training: SURF's pseudo-labels and temporal crops, SEQUEL's synthesis."""

from sb3_sequel.augment.latent_interpolation import SynthesizedPool, steps_to_keep, synthesize, zeta_schedule
from sb3_sequel.augment.pseudo_label import PseudoLabeler, pseudo_labels, uniform_pool
from sb3_sequel.augment.temporal_crop import TemporalCrop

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
