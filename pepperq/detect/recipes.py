"""Named training recipes (``pepperq train --recipe NAME``): the settings that measured best for a kind of data.

A recipe is data: the ``pepperq train`` option values it stands for and its augmentation. Options given on
the command line win over the recipe's (an option counts as given when it was typed, even at its default
value). ``few-shot`` is the recipe for fine-tuning on a handful of labelled real photographs; its values
were chosen on the Laboro Tomato benchmark (``benchmarks/bench_laboro.py``; figures in
``pepperq/models/MODEL_CARD.md``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any, Mapping

from pepperq.detect.data import AugmentSettings

__all__ = ["MIN_IMAGES_FOR_VAL_SPLIT", "RECIPES", "Recipe", "auto_val_fraction"]

#: Below this many labelled images no validation split is held out: a split of one or two images
#: measures noise, and every image is worth more as training data. The final weights are then the model.
MIN_IMAGES_FOR_VAL_SPLIT = 20

#: The validation fraction used at and above :data:`MIN_IMAGES_FOR_VAL_SPLIT` images.
DEFAULT_VAL_FRACTION = 0.1


@dataclass(frozen=True)
class Recipe:
    """One named recipe.

    Attributes:
        name: the ``--recipe`` value.
        description: one line for ``--help`` and the run's metadata.
        options: ``pepperq train`` option destinations (``lr``, ``batch_size``, ...) -> value.
        augment: the augmentation of the training images.
    """

    name: str
    description: str
    options: Mapping[str, Any] = field(default_factory=dict)
    augment: AugmentSettings = field(default_factory=AugmentSettings)

    def __post_init__(self) -> None:
        object.__setattr__(self, "options", MappingProxyType(dict(self.options)))


#: Real photographs vary in white balance, exposure, saturation, focus and noise; fruit hang every way up.
#: Hue moves only a few degrees (colour is the ripeness).
REAL_PHOTO_AUGMENT = AugmentSettings(hflip_prob=0.5, vflip_prob=0.5, brightness=0.2, contrast=0.3, saturation=0.3,
                                     hue_deg=4.0, white_balance=0.1, blur_prob=0.2, noise_std=0.02,
                                     scale_jitter=(0.7, 1.4))

RECIPES: Mapping[str, Recipe] = MappingProxyType({
    "default": Recipe("default", "the options' own defaults (training on simulated or plentiful data)"),
    "few-shot": Recipe(
        "few-shot",
        "fine-tuning on 5-50 labelled real photographs: ImageNet backbone, no validation split below "
        f"{MIN_IMAGES_FOR_VAL_SPLIT} images, a step budget, real-photo augmentation",
        options={"backbone": "efficientnet_lite0_fpn", "lr": 1e-3, "warmup_iters": 50, "freeze_backbone_iters": 100,
                 # The backbone at a tenth of lr: at the full rate its stride-32 stage died (output the same for
                 # every image); on 10 random Laboro frames (seed 0, held out) best F1@0.4 56.1 at 1, 63.5 with
                 # the backbone fixed (0), 68.7 at 0.1.
                 "backbone_lr_factor": 0.1,
                 # 1500 steps: on 10 random Laboro frames best F1@0.4 47.6 after 600, 50.8 after 1500, 51.7 after
                 # 2540 (twice the time for 0.9 more); ~27 min on one core of this machine.
                 "crop": 256, "batch_size": 4, "epochs": 100_000, "max_steps": 1500, "val_every_steps": 100,
                 "threads": 1},
        augment=REAL_PHOTO_AUGMENT,
    ),
})


def auto_val_fraction(num_images: int) -> float:
    """The validation fraction when none is asked for: none below :data:`MIN_IMAGES_FOR_VAL_SPLIT` images."""
    return 0.0 if num_images < MIN_IMAGES_FOR_VAL_SPLIT else DEFAULT_VAL_FRACTION
