"""The ONNX generator's contract: what capture reads from a model's metadata.

A SurfaceNet ONNX model carries one metadata entry, key :data:`METADATA_KEY`, whose value is a
JSON object (schema version :data:`SCHEMA_VERSION`)::

    {
      "schema": 1,
      "name": "surfacenet-compact", "version": "0.1.0",
      "input": {"name": "image", "layout": "NCHW", "channels": 3,
                "encoding": "srgb",          # "srgb" (photo as stored) or "linear"
                "range": [-1.0, 1.0],        # [0, 1] photo values are mapped affinely onto this
                "multiple_of": 8,            # H and W must be multiples of this
                "light": "flash-offset"},    # optional: 3 more input channels after the photo's,
                                             # surfacenet_cli.light's encoding (channels is then 6)
      "output": {"name": "maps", "layout": "NCHW",
                 "maps": {"diffuse":   {"channels": [0, 3],  "range": [0, 1]},
                          "normal":    {"channels": [3, 6],  "range": [-1, 1]},
                          "roughness": {"channels": [6, 7],  "range": [0, 1]},
                          "specular":  {"channels": [7, 10], "range": [0, 1]}}},
      "tile": {"size": 256, "overlap": 64,    # recommended tiling, and (optional)
               "level": true},                # advises levelling the tiles (tiling.py)
      ...                                     # free-form extras (config, metrics, data)
    }

Output values follow :mod:`surfacenet_cli.conventions` (linear maps, unit normals, +Y up), so
only the channel layout and the value ranges are read from the model: values are mapped from
``range`` onto the convention's range, then clipped.

Numpy-only: imported by the capture path.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from .conventions import MAP_NAMES, MAPS
from .errors import ModelError

__all__ = [
    "METADATA_KEY",
    "SCHEMA_VERSION",
    "InputSpec",
    "OutputMapSpec",
    "ModelContract",
    "default_contract",
    "parse_contract",
]

METADATA_KEY = "surfacenet"
SCHEMA_VERSION = 1


@dataclass(frozen=True)
class InputSpec:
    """The generator's image input."""

    name: str = "image"
    encoding: str = "srgb"
    range: tuple[float, float] = (-1.0, 1.0)
    multiple_of: int = 8
    channels: int = 3
    #: the encoding of the input channels after the photo's (``light.LIGHT_ENCODING``), or None.
    light: str | None = None

    @property
    def light_channels(self) -> int:
        """Input channels after the photo's 3 (0 without light channels)."""
        return self.channels - 3


@dataclass(frozen=True)
class OutputMapSpec:
    """Where one map lives in the output tensor, and its value range there."""

    start: int
    stop: int
    range: tuple[float, float]


@dataclass(frozen=True)
class ModelContract:
    """The parsed contract; see the module docstring."""

    name: str
    version: str
    input: InputSpec
    output_name: str
    maps: Mapping[str, OutputMapSpec]
    tile_size: int = 256
    tile_overlap: int = 64
    extras: Mapping[str, Any] = field(default_factory=dict)
    tile_level: bool = False

    @property
    def output_channels(self) -> int:
        return max(spec.stop for spec in self.maps.values())

    def to_json(self) -> str:
        """Serialise back to the metadata JSON (inverse of :func:`parse_contract`)."""
        doc = dict(self.extras)
        doc.update(
            {
                "schema": SCHEMA_VERSION,
                "name": self.name,
                "version": self.version,
                "input": {
                    "name": self.input.name,
                    "layout": "NCHW",
                    "channels": self.input.channels,
                    "encoding": self.input.encoding,
                    "range": list(self.input.range),
                    "multiple_of": self.input.multiple_of,
                    **({"light": self.input.light} if self.input.light else {}),
                },
                "output": {
                    "name": self.output_name,
                    "layout": "NCHW",
                    "maps": {
                        name: {"channels": [spec.start, spec.stop], "range": list(spec.range)}
                        for name, spec in self.maps.items()
                    },
                },
                "tile": {"size": self.tile_size, "overlap": self.tile_overlap,
                         **({"level": True} if self.tile_level else {})},
            }
        )
        return json.dumps(doc, sort_keys=True)


def default_contract(
    name: str = "surfacenet",
    version: str = "0.0.0",
    input_name: str = "image",
    output_name: str = "maps",
    input_range: tuple[float, float] = (-1.0, 1.0),
    tile_size: int = 256,
    tile_overlap: int = 64,
    extras: Mapping[str, Any] | None = None,
    light: str | None = None,
    tile_level: bool = False,
) -> ModelContract:
    """The contract of a generator that outputs the conventional 10-channel stack (and takes the
    light-offset channels after the photo's where ``light`` names their encoding)."""
    from .conventions import CHANNEL_SLICES
    from .light import LIGHT_CHANNELS

    maps = {
        map_name: OutputMapSpec(sl.start, sl.stop, MAPS[map_name].value_range)
        for map_name, sl in CHANNEL_SLICES.items()
    }
    return ModelContract(
        name=name,
        version=version,
        input=InputSpec(name=input_name, range=input_range, light=light,
                        channels=3 + (LIGHT_CHANNELS if light else 0)),
        output_name=output_name,
        maps=maps,
        tile_size=tile_size,
        tile_overlap=tile_overlap,
        extras=dict(extras or {}),
        tile_level=tile_level,
    )


def _flag(value: Any, what: str) -> bool:
    if not isinstance(value, bool):
        raise ModelError(f"{what} must be true or false, got {value!r}")
    return value


def _pair(value: Any, what: str) -> tuple[float, float]:
    if not (isinstance(value, (list, tuple)) and len(value) == 2):
        raise ModelError(f"{what} must be a [low, high] pair, got {value!r}")
    low, high = float(value[0]), float(value[1])
    if not high > low:
        raise ModelError(f"{what} must have high > low, got {value!r}")
    return low, high


def parse_contract(text: str | None) -> ModelContract:
    """Parse and validate the metadata JSON; raises :class:`ModelError` saying what is wrong."""
    if text is None:
        raise ModelError(f"model has no {METADATA_KEY!r} metadata (not a SurfaceNet generator)")
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ModelError(f"model metadata {METADATA_KEY!r} is not valid JSON: {exc}") from None
    if not isinstance(doc, dict):
        raise ModelError(f"model metadata {METADATA_KEY!r} must be a JSON object")
    if doc.get("schema") != SCHEMA_VERSION:
        raise ModelError(
            f"model metadata schema {doc.get('schema')!r} is not supported (expected {SCHEMA_VERSION})"
        )
    try:
        inp = doc["input"]
        out = doc["output"]
        encoding = inp.get("encoding", "srgb")
        if encoding not in ("srgb", "linear"):
            raise ModelError(f"input encoding must be 'srgb' or 'linear', got {encoding!r}")
        if inp.get("layout", "NCHW") != "NCHW" or out.get("layout", "NCHW") != "NCHW":
            raise ModelError("only NCHW layouts are supported")
        input_spec = InputSpec(
            name=str(inp["name"]),
            encoding=encoding,
            range=_pair(inp.get("range", [0, 1]), "input range"),
            multiple_of=int(inp.get("multiple_of", 1)),
            channels=int(inp.get("channels", 3)),
            light=inp.get("light"),
        )
        if input_spec.light is None and input_spec.channels != 3:
            raise ModelError(f"input must have 3 channels, got {input_spec.channels}")
        if input_spec.light is not None:
            from .light import LIGHT_CHANNELS, LIGHT_ENCODING

            if input_spec.light != LIGHT_ENCODING:
                raise ModelError(f"input light encoding {input_spec.light!r} is unknown; valid: {LIGHT_ENCODING!r}")
            if input_spec.channels != 3 + LIGHT_CHANNELS:
                raise ModelError(f"input with {LIGHT_ENCODING!r} light channels must have {3 + LIGHT_CHANNELS} "
                                 f"channels, got {input_spec.channels}")
        if input_spec.multiple_of < 1:
            raise ModelError("input multiple_of must be >= 1")
        maps: dict[str, OutputMapSpec] = {}
        for map_name, spec in out["maps"].items():
            if map_name not in MAPS:
                raise ModelError(f"output map {map_name!r} is unknown; valid maps: {', '.join(MAP_NAMES)}")
            start, stop = (int(v) for v in spec["channels"])
            if stop - start != MAPS[map_name].channels or start < 0:
                raise ModelError(
                    f"output map {map_name!r} must span {MAPS[map_name].channels} channels, got [{start}, {stop})"
                )
            maps[map_name] = OutputMapSpec(start, stop, _pair(spec.get("range", MAPS[map_name].value_range),
                                                              f"{map_name} range"))
        missing = [m for m in MAP_NAMES if m not in maps]
        if missing:
            raise ModelError(f"model output lacks map(s): {', '.join(missing)}")
        tile = doc.get("tile", {})
        extras = {k: v for k, v in doc.items() if k not in ("schema", "name", "version", "input", "output", "tile")}
        return ModelContract(
            name=str(doc.get("name", "unnamed")),
            version=str(doc.get("version", "0")),
            input=input_spec,
            output_name=str(out["name"]),
            maps=maps,
            tile_size=int(tile.get("size", 256)),
            tile_overlap=int(tile.get("overlap", 64)),
            extras=extras,
            tile_level=_flag(tile.get("level", False), "tile level"),
        )
    except ModelError:
        raise
    except (KeyError, TypeError, ValueError, AttributeError) as exc:
        raise ModelError(f"model metadata {METADATA_KEY!r} is malformed: {exc!r}") from None
