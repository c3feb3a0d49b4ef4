"""Procedural SVBRDF materials for training (numpy only; torch only for :func:`to_svbrdf_tensor`).

``generate_material(seed, size, family)`` draws one material from one of the :data:`FAMILIES`
(optionally mixed with a second one); see :mod:`.material` for the normal-from-height convention,
:mod:`.families` for the structures and :mod:`.palettes` for colours and metal reflectances.
"""

from .families import Layer, mix_layers
from .material import (
    DEFAULT_MIX_PROBABILITY,
    FAMILIES,
    GENERATOR_VERSION,
    ROUGHNESS_RANGE,
    FamilySpec,
    Material,
    family_names,
    generate_material,
    get_family,
    height_to_normal,
    to_svbrdf_array,
    to_svbrdf_tensor,
)
from .palettes import METALS

__all__ = [
    "DEFAULT_MIX_PROBABILITY",
    "FAMILIES",
    "GENERATOR_VERSION",
    "ROUGHNESS_RANGE",
    "METALS",
    "FamilySpec",
    "Layer",
    "Material",
    "family_names",
    "generate_material",
    "get_family",
    "height_to_normal",
    "mix_layers",
    "to_svbrdf_array",
    "to_svbrdf_tensor",
]
