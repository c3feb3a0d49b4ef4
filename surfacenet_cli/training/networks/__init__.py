"""SurfaceNet networks: the generator (registry :data:`GENERATORS`) and discriminators
(registry :data:`DISCRIMINATORS`), both built from config dicts."""

from __future__ import annotations

from .discriminator import DISCRIMINATORS, DiscriminatorConfig, build_discriminator, discriminator_config
from .flops import count_flops, count_parameters
from .generator import (
    DEFAULT_GENERATOR,
    GENERATORS,
    OUTPUT_STRIDE,
    GeneratorConfig,
    SurfaceNetGenerator,
    activate_maps,
    build_generator,
    expand_state_dict,
    generator_config,
    with_light,
    zero_unreached_aspp_taps,
)

__all__ = [
    "DEFAULT_GENERATOR",
    "GENERATORS",
    "OUTPUT_STRIDE",
    "GeneratorConfig",
    "SurfaceNetGenerator",
    "activate_maps",
    "build_generator",
    "expand_state_dict",
    "generator_config",
    "with_light",
    "zero_unreached_aspp_taps",
    "DISCRIMINATORS",
    "DiscriminatorConfig",
    "build_discriminator",
    "discriminator_config",
    "count_flops",
    "count_parameters",
]
