"""The SurfaceNet generator: atrous ResNet + ASPP encoder, upsampling decoder with input skips,
shared full-resolution features and one head per map.

Layout (paper, Sec. 3.1; ``H, W`` multiples of 8)::

    photo (B,3,H,W) in [-1,1] ─ ResNet (output stride 8) ─ ASPP ──> (B,A,H/8,W/8)
      ├─ area-downsampled photo ─┐
      │              [cat] ─ ConvTranspose 4×4/2 + BN + ReLU + residual layers ─> H/4
      ├─ ...                    (×3: H/4, H/2, H)
      └─ full-res photo ─ [cat] ─ optional 3×3 refine blocks ─> F shared maps at (H, W)
    optional encoder skips: ResNet layer1 (H/4) and stem (H/2) ─ 1×1 conv + BN + ReLU ─ [cat]
      into the decoder stages whose input is at H/4 and H/2
    F maps ─ head per map (conv) ─ activations ─> (B,10,H,W), order of conventions.MAP_NAMES

Heads enforce the ranges of :mod:`surfacenet_cli.conventions`: diffuse, roughness and specular
through a sigmoid (in [0, 1]); the normal head predicts (x, y) through ``tanh`` and z through
``softplus + 1e-3`` (so z > 0) and is normalised to unit length. Activations are computed in
float32 even under bf16 autocast, so the output is always float32.

Paper Table 3 variants: ``decoder="interpolate"`` (base: ASPP features bilinearly upsampled to
full resolution, one 3×3 conv-BN-ReLU) vs ``"learned"`` (the transposed-convolution cascade), and
``input_skips`` on/off (concatenating the downsampled photo at every decoder stage).

``encoder_skips`` (not in the paper) also gives the decoder the backbone's own features at 1/4
and 1/2 scale (layer1's output and the stem's): the paper's decoder sees fine detail only as
downsampled photos, while relief is local and high-frequency. The decoder input channels that
read them start at zero, so such a generator starts as exactly the one without them
(:func:`expand_state_dict` turns the weights of one into the other's).

``light_channels`` (not in the paper) widens the input from the photo's 3 channels to 3 + the
light-offset channels of :mod:`surfacenet_cli.light` (where the flash is relative to each pixel,
or zeros where that is unknown), read by the stem and, beside the photo, by every input skip.
Their weights start at zero too, so such a generator also starts as the one without them, and a
3-channel input is taken as "light unknown" (zeros appended).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from ...conventions import MAP_NAMES, MAPS
from .aspp import ASPPHead, zero_unreached_taps
from .backbone import BasicBlock, ResNet, load_torchvision_weights

__all__ = [
    "DEFAULT_GENERATOR",
    "OUTPUT_STRIDE",
    "activate_maps",
    "GeneratorConfig",
    "GENERATORS",
    "SurfaceNetGenerator",
    "build_generator",
    "expand_state_dict",
    "generator_config",
    "with_light",
    "zero_unreached_aspp_taps",
]

DECODERS = ("learned", "interpolate")
INPUT_NORMS = ("none", "imagenet")
_IMAGENET_MEAN = (0.485, 0.456, 0.406)
_IMAGENET_STD = (0.229, 0.224, 0.225)


@dataclass(frozen=True)
class GeneratorConfig:
    """Everything that defines a generator's architecture (the checkpoint's ``generator_config``).

    Attributes:
        name: preset the config derives from (informational once resolved).
        block, layers, widths, stem: the ResNet backbone (see :class:`ResNet`).
        aspp_channels: width of ASPP and of its 3×3 refinement.
        aspp_rates: atrous rates of the three 3×3 ASPP branches.
        aspp_dropout: dropout after the ASPP projection.
        aspp_image_pooling: ASPP's global image-pooling branch (the paper). Off, every output
            pixel depends only on a finite neighbourhood, so overlapping capture tiles agree
            (with it, each tile's own summary shifts the maps in tile-sized blocks).
        decoder: ``"learned"`` (transposed convs) or ``"interpolate"`` (Table 3 base).
        decoder_channels: widths of the three upsampling blocks (at H/4, H/2, H); the last one is
            the number of shared full-resolution feature maps (paper: 256).
        residual_layers: residual (BasicBlock) layers after each upsampling: one count for all three
            blocks or one per block (refine blocks use the last).
        refine_blocks: extra full-resolution conv-BN-ReLU + residual blocks (authors' code: 1).
        input_skips: concatenate the area-downsampled photo before every decoder stage.
        encoder_skips: concatenate projected backbone features before the decoder stages whose
            input is at H/4 (layer1's output) and H/2 (the stem's); needs the learned decoder.
        encoder_skip_channels: channels of each encoder-skip projection (1×1 conv + BN + ReLU).
        head_kernel: kernel size of each map head (authors' code: 1).
        light_channels: 0 (the photo alone) or :data:`surfacenet_cli.light.LIGHT_CHANNELS`: the
            input is then ``(B, 3 + light_channels, H, W)``, the photo followed by the channels.
        input_norm: ``"imagenet"`` re-normalises the [-1, 1] photo with ImageNet mean/std (for
            torchvision ImageNet backbone weights); ``"none"`` feeds it as is.
        backbone_weights: optional path of a torchvision-format ResNet state_dict, loaded at build
            time (not stored in a resolved config: the weights then live in the state_dict).
    """

    name: str = "custom"
    block: str = "basic"
    layers: tuple[int, ...] = (2, 2, 2, 2)
    widths: tuple[int, ...] = (64, 128, 256, 512)
    stem: int = 64
    aspp_channels: int = 256
    aspp_rates: tuple[int, ...] = (12, 24, 36)
    aspp_dropout: float = 0.0
    aspp_image_pooling: bool = True
    decoder: str = "learned"
    decoder_channels: tuple[int, ...] = (256, 256, 256)
    residual_layers: int | tuple[int, ...] = 1
    refine_blocks: int = 0
    input_skips: bool = True
    encoder_skips: bool = False
    encoder_skip_channels: int = 16
    head_kernel: int = 1
    light_channels: int = 0
    input_norm: str = "none"
    backbone_weights: str | None = None

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-able dict (tuples as lists); ``build_generator`` accepts it back."""
        return {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(self).items()}


#: preset name -> config. ``compact`` is the default for CPU training and capture.
GENERATORS: dict[str, GeneratorConfig] = {
    # Paper: DeepLabV3 ResNet-101 at output stride 8, ASPP 256, 256 shared full-res maps.
    "paper": GeneratorConfig(
        name="paper", block="bottleneck", layers=(3, 4, 23, 3), widths=(64, 128, 256, 512), stem=64,
        aspp_channels=256, aspp_dropout=0.5, decoder_channels=(256, 256, 256), refine_blocks=1,
    ),
    # The authors' released code: the same with ResNet-50.
    "resnet50": GeneratorConfig(
        name="resnet50", block="bottleneck", layers=(3, 4, 6, 3), widths=(64, 128, 256, 512), stem=64,
        aspp_channels=256, aspp_dropout=0.5, decoder_channels=(256, 256, 256), refine_blocks=1,
    ),
    # CPU default: a narrow ResNet-18-like atrous trunk; see docs/architecture.md for the measurements
    # that chose it. Its state_dict names are frozen: trained checkpoints must keep loading.
    "compact": GeneratorConfig(
        name="compact", block="basic", layers=(2, 2, 2, 2), widths=(32, 64, 128, 128), stem=32,
        aspp_channels=128, aspp_dropout=0.0, decoder_channels=(64, 32, 16), residual_layers=1,
        refine_blocks=0, head_kernel=3,
    ),
}

DEFAULT_GENERATOR = "compact"


def generator_config(config: Mapping[str, Any] | GeneratorConfig | str | None = None) -> GeneratorConfig:
    """Resolve ``config`` into a :class:`GeneratorConfig`.

    ``config`` is a preset name, a dict (its ``name`` picks the preset, default ``compact``; the
    other keys override the preset's fields) or a config. Unknown names or keys raise ``ValueError``
    listing the valid ones.
    """
    if isinstance(config, GeneratorConfig):
        cfg = config
    else:
        if config is None or isinstance(config, str):
            config = {"name": config or DEFAULT_GENERATOR}
        overrides = dict(config)
        name = overrides.pop("name", DEFAULT_GENERATOR)
        if name not in GENERATORS:
            raise ValueError(f"unknown generator {name!r}; valid generators: {', '.join(GENERATORS)}")
        fields = {f.name for f in dataclasses.fields(GeneratorConfig)}
        unknown = sorted(set(overrides) - fields)
        if unknown:
            raise ValueError(f"unknown generator option(s) {', '.join(unknown)}; valid: {', '.join(sorted(fields))}")
        for key, value in overrides.items():
            if isinstance(value, list):
                overrides[key] = tuple(value)
        cfg = dataclasses.replace(GENERATORS[name], **overrides)
    if cfg.decoder not in DECODERS:
        raise ValueError(f"unknown decoder {cfg.decoder!r}; valid decoders: {', '.join(DECODERS)}")
    if cfg.input_norm not in INPUT_NORMS:
        raise ValueError(f"unknown input_norm {cfg.input_norm!r}; valid: {', '.join(INPUT_NORMS)}")
    if len(cfg.decoder_channels) != 3:
        raise ValueError(f"decoder_channels needs 3 widths (H/4, H/2, H), got {list(cfg.decoder_channels)}")
    if isinstance(cfg.residual_layers, tuple) and len(cfg.residual_layers) != 3:
        raise ValueError(f"residual_layers needs 1 or 3 counts, got {list(cfg.residual_layers)}")
    if cfg.head_kernel % 2 != 1:
        raise ValueError(f"head_kernel must be odd, got {cfg.head_kernel}")
    if cfg.encoder_skips and cfg.decoder != "learned":
        raise ValueError("encoder_skips needs decoder 'learned' (the interpolate decoder has no H/4, H/2 stages)")
    from ...light import LIGHT_CHANNELS

    if cfg.light_channels not in (0, LIGHT_CHANNELS):
        raise ValueError(f"light_channels must be 0 or {LIGHT_CHANNELS}, got {cfg.light_channels}")
    if cfg.encoder_skips and cfg.encoder_skip_channels < 1:
        raise ValueError(f"encoder_skip_channels must be positive, got {cfg.encoder_skip_channels}")
    return cfg


def _area_down(image: torch.Tensor, factor: int) -> torch.Tensor:
    # H and W are multiples of 8, so box filtering by an exact power of two is the area
    # downsampling and keeps sizes exact (and ONNX-exportable with dynamic shapes).
    return image if factor == 1 else F.avg_pool2d(image, factor, stride=factor)


class UpBlock(nn.Module):
    """×2 transposed convolution + BN + ReLU, then residual layers: ``(B,in,h,w) -> (B,out,2h,2w)``."""

    def __init__(self, in_ch: int, out_ch: int, residual_layers: int) -> None:
        super().__init__()
        # kernel 4, stride 2, padding 1 doubles any size exactly: (h - 1)·2 - 2 + 4 = 2h.
        self.up = nn.ConvTranspose2d(in_ch, out_ch, 4, stride=2, padding=1, bias=False)
        self.bn = nn.BatchNorm2d(out_ch)
        self.relu = nn.ReLU(inplace=True)
        self.res = nn.Sequential(*[BasicBlock(out_ch, out_ch) for _ in range(residual_layers)])

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.res(self.relu(self.bn(self.up(x))))


def _projection(in_ch: int, out_ch: int) -> nn.Sequential:
    """1×1 conv + BN + ReLU: an encoder skip's few channels."""
    return nn.Sequential(nn.Conv2d(in_ch, out_ch, 1, bias=False), nn.BatchNorm2d(out_ch), nn.ReLU(inplace=True))


class SameBlock(nn.Module):
    """3×3 conv + BN + ReLU, then residual layers, at constant resolution."""

    def __init__(self, in_ch: int, out_ch: int, residual_layers: int) -> None:
        super().__init__()
        self.conv = nn.Conv2d(in_ch, out_ch, 3, padding=1, bias=False)
        self.bn = nn.BatchNorm2d(out_ch)
        self.relu = nn.ReLU(inplace=True)
        self.res = nn.Sequential(*[BasicBlock(out_ch, out_ch) for _ in range(residual_layers)])

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.res(self.relu(self.bn(self.conv(x))))


def activate_maps(raw: Mapping[str, torch.Tensor]) -> torch.Tensor:
    """Head outputs (pre-activation, per map) -> the ``(B, 10, H, W)`` float32 stack.

    diffuse/roughness/specular: sigmoid -> [0, 1]; normal: ``(tanh x, tanh y, softplus z + 1e-3)``
    normalised to unit length (z > 0).
    """
    out = []
    for name in MAP_NAMES:
        # Contiguous first: the channel slices of a channels-last tensor are strided, and
        # elementwise kernels on them were ~20x slower (tanh 22 ms for a (6, 2, 128, 128) slice).
        value = raw[name].float().contiguous()
        if name == "normal":
            xy = torch.tanh(value[:, :2])
            z = F.softplus(value[:, 2:3]) + 1e-3
            n = torch.cat([xy, z], dim=1)
            value = n / torch.sqrt((n * n).sum(dim=1, keepdim=True))
        else:
            value = torch.sigmoid(value)
        out.append(value)
    return torch.cat(out, dim=1)


class SurfaceNetGenerator(nn.Module):
    """Photo -> SVBRDF maps.

    Shape:
        input ``(B, 3, H, W)`` float, sRGB photo mapped to [-1, 1], H and W multiples of 8; with
        ``light_channels`` ``L``, ``(B, 3 + L, H, W)``: the photo, then the light-offset channels
        as :func:`surfacenet_cli.light.light_channels` defines them (a 3-channel input gets zeros,
        "light unknown");
        output ``(B, 10, H, W)`` float32 in the conventions (see :func:`activate_maps`).

    Attributes:
        config: the resolved :class:`GeneratorConfig` as a plain dict (``backbone_weights`` cleared).
    """

    def __init__(self, config: GeneratorConfig) -> None:
        super().__init__()
        self.config = dataclasses.replace(config, backbone_weights=None).to_dict()
        self.input_skips = config.input_skips
        self.learned = config.decoder == "learned"
        if config.input_norm == "imagenet":
            mean = torch.tensor(_IMAGENET_MEAN).view(1, 3, 1, 1)
            std = torch.tensor(_IMAGENET_STD).view(1, 3, 1, 1)
        else:
            mean, std = torch.zeros(1, 3, 1, 1), torch.ones(1, 3, 1, 1)
        # [-1, 1] -> ((x + 1) / 2 - mean) / std, as one affine map: x * scale + shift.
        scale = (0.5 / std) if config.input_norm == "imagenet" else std
        shift = ((0.5 - mean) / std) if config.input_norm == "imagenet" else mean
        self.light_channels = config.light_channels
        if self.light_channels:
            # The light channels go in as they are (the normalisation is the photo's).
            scale = torch.cat([scale, torch.ones(1, self.light_channels, 1, 1)], 1)
            shift = torch.cat([shift, torch.zeros(1, self.light_channels, 1, 1)], 1)
        self.register_buffer("in_scale", scale, persistent=False)
        self.register_buffer("in_shift", shift, persistent=False)
        self.backbone = ResNet(config.block, config.layers, config.widths, config.stem)
        if config.backbone_weights:
            load_torchvision_weights(self.backbone, config.backbone_weights)
        self.aspp = ASPPHead(self.backbone.out_channels, config.aspp_channels, config.aspp_rates, config.aspp_dropout,
                             config.aspp_image_pooling)
        skip = 3 if config.input_skips else 0
        res = config.residual_layers
        res = tuple(res) if isinstance(res, tuple) else (res,) * 3
        self.encoder_skips = config.encoder_skips
        #: decoder weight key -> its input channels without encoder skips (the rest read the skips).
        self.grown_inputs: dict[str, int] = {}
        #: weight key -> (its input-channel dim, where its light channels start): they are last.
        self.light_inputs: dict[str, tuple[int, int]] = {}
        if self.learned:
            widths = (config.aspp_channels, *config.decoder_channels)
            self.decoder = nn.ModuleList(UpBlock(widths[i] + skip, widths[i + 1], res[i]) for i in range(3))
            if self.encoder_skips:
                self._add_encoder_skips(config.encoder_skip_channels)
        else:
            self.decoder = nn.ModuleList([SameBlock(config.aspp_channels + skip, config.decoder_channels[-1], 0)])
        features = config.decoder_channels[-1]
        self.refine = nn.ModuleList(
            SameBlock(features + skip, features, res[-1]) for _ in range(config.refine_blocks)
        )
        self.features = features
        pad = config.head_kernel // 2
        self.heads = nn.ModuleDict(
            {name: nn.Conv2d(features, MAPS[name].channels, config.head_kernel, padding=pad) for name in MAP_NAMES}
        )
        if self.light_channels:
            self._add_light_inputs()

    def _add_light_inputs(self) -> None:
        """Zero weights for the light channels on every layer that reads the input: the stem and,
        with input skips, each decoder stage and refine block (as their last input channels).

        Added after everything else is built and drawn from no RNG, so the rest is initialised
        exactly as without them, and the output is the generator's without light channels until
        training moves these weights (they get gradients: their inputs are not zero)."""
        n = self.light_channels
        layers: list[tuple[str, nn.Module, int]] = [("backbone.conv1.weight", self.backbone.conv1, 1)]
        if self.input_skips:
            for i, block in enumerate(self.decoder):
                # ConvTranspose2d weights are (in, out, kh, kw), Conv2d's (out, in, kh, kw).
                layers.append((f"decoder.{i}.up.weight", block.up, 0) if self.learned
                              else (f"decoder.{i}.conv.weight", block.conv, 1))
            layers += [(f"refine.{i}.conv.weight", block.conv, 1) for i, block in enumerate(self.refine)]
        for key, layer, dim in layers:
            self.light_inputs[key] = (dim, layer.in_channels)
            shape = list(layer.weight.shape)
            shape[dim] = n
            layer.weight = nn.Parameter(torch.cat([layer.weight.detach(), layer.weight.new_zeros(shape)], dim))
            layer.in_channels += n

    def _add_encoder_skips(self, channels: int) -> None:
        """Projections of layer1 (H/4) and the stem (H/2) for decoder stages 1 and 2 (whose input is
        at H/4 and H/2), whose transposed convolutions get ``channels`` more, zero, input channels.

        Zero weights on the new inputs make the output exactly the network's without them, and
        they still get gradients (their inputs are not zero). Nothing here draws from the global
        RNG (the projections are initialised from a forked stream seeded from the current seed):
        built after the same seed, the rest of this generator, and whatever is built after it
        (the discriminator), is initialised exactly as without encoder skips.
        """
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(torch.initial_seed() ^ 0x5EED5)
            self.encoder_proj = nn.ModuleList([
                _projection(self.backbone.layer1_channels, channels),
                _projection(self.backbone.stem_channels, channels),
            ])
        for i in (1, 2):
            up = self.decoder[i].up
            self.grown_inputs[f"decoder.{i}.up.weight"] = up.in_channels
            # ConvTranspose2d weights are (in, out, kh, kw): the new inputs are trailing rows.
            zeros = up.weight.new_zeros((channels, *up.weight.shape[1:]))
            up.weight = nn.Parameter(torch.cat([up.weight.detach(), zeros]))
            up.in_channels += channels

    def _cat(self, feat: torch.Tensor, image: torch.Tensor, factor: int,
             encoded: torch.Tensor | None = None) -> torch.Tensor:
        # Order [features, photo, encoder skip, light]: the later additions come last, so the
        # weights of a generator without them are leading slices (see expand_state_dict).
        parts = [feat]
        photo = image[:, :3] if self.light_channels else image
        if self.input_skips:
            parts.append(_area_down(photo, factor).to(feat.dtype))
        if encoded is not None:
            parts.append(encoded.to(feat.dtype))
        if self.input_skips and self.light_channels:
            parts.append(_area_down(image[:, 3:], factor).to(feat.dtype))
        return torch.cat(parts, dim=1) if len(parts) > 1 else feat

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        if not (torch.onnx.is_in_onnx_export() or torch.compiler.is_compiling() or torch.jit.is_tracing()):
            channels = (3, 3 + self.light_channels) if self.light_channels else (3,)
            if image.ndim != 4 or image.shape[1] not in channels:
                want = " or ".join(f"(B, {c}, H, W)" for c in channels)
                raise ValueError(f"generator input must be {want}, got {tuple(image.shape)}")
            if image.shape[2] % 8 or image.shape[3] % 8:
                raise ValueError(f"generator input H and W must be multiples of 8, got {tuple(image.shape[2:])}")
            if image.shape[1] == 3 and self.light_channels:
                image = with_light(image, None, self.light_channels)
        x = image * self.in_scale + self.in_shift
        if self.encoder_skips:
            half, quarter, deep = self.backbone.forward_pyramid(x)
            encoded = [None, self.encoder_proj[0](quarter), self.encoder_proj[1](half)]
            feat = self.aspp(deep)
        else:
            encoded = [None, None, None]
            feat = self.aspp(self.backbone(x))
        if self.learned:
            for i, block in enumerate(self.decoder):
                feat = block(self._cat(feat, image, 8 >> i, encoded[i]))
        else:
            feat = F.interpolate(feat, size=image.shape[2:], mode="bilinear", align_corners=False)
            feat = self.decoder[0](self._cat(feat, image, 1))
        for block in self.refine:
            feat = block(self._cat(feat, image, 1))
        return activate_maps({name: head(feat) for name, head in self.heads.items()})


#: Backbone output stride of every generator: features are (H/8, W/8).
OUTPUT_STRIDE = 8


def zero_unreached_aspp_taps(state: Mapping[str, torch.Tensor], config: Mapping[str, Any],
                             crop_size: int) -> tuple[dict[str, torch.Tensor], list[int]]:
    """A generator state dict whose ASPP branches that ``crop_size`` crops cannot reach keep only
    their centre tap (:func:`.aspp.zero_unreached_taps` at ``crop_size / OUTPUT_STRIDE``).

    Returns:
        The state dict and the rates whose branches were changed.
    """
    rates = generator_config(dict(config)).aspp_rates
    return zero_unreached_taps(state, "aspp.0.", rates, crop_size // OUTPUT_STRIDE)


def with_light(image: torch.Tensor, light: torch.Tensor | None, channels: int) -> torch.Tensor:
    """The input of a generator with ``channels`` light channels: ``image`` ``(B, 3, H, W)`` and
    ``light`` ``(B, channels, H, W)`` concatenated; ``None`` (light unknown) gives zeros."""
    if light is None:
        light = image.new_zeros((image.shape[0], channels, *image.shape[2:]))
    return torch.cat([image, light.to(image.dtype)], 1)


def expand_state_dict(state: Mapping[str, torch.Tensor], model: SurfaceNetGenerator) -> dict[str, torch.Tensor]:
    """The weights of a generator without encoder skips and/or light channels, for ``model``
    (the same with them).

    Every key of ``state`` keeps its value; the weights that ``model`` widened get ``state``'s
    values on the input channels ``state`` has and zeros on the new ones (encoder-skip and light
    inputs, each in its place); the projections (``encoder_proj.*``) keep ``model``'s own initial
    values where ``state`` has none. The result loads into ``model`` strictly and computes what
    ``state`` computes (float rounding aside, the light channels of any value), in eval and in
    training mode.

    Raises:
        ValueError: ``state`` differs from ``model`` in anything else (naming the first keys),
            or ``model`` has neither encoder skips nor light channels.
    """
    if not model.grown_inputs and not model.light_inputs:
        raise ValueError("the model has no encoder skips or light channels to expand into")
    own = model.state_dict()
    new_keys = {k for k in own if k.startswith("encoder_proj.")}
    missing = sorted(set(own) - set(state) - new_keys)
    unexpected = sorted(set(state) - set(own))
    if missing or unexpected:
        raise ValueError(f"missing keys {missing[:4]}, unexpected keys {unexpected[:4]}")
    has_skips = any(k.startswith("encoder_proj.") for k in state)
    stem = "backbone.conv1.weight"
    has_light = model.light_channels > 0 and state[stem].shape[1] == own[stem].shape[1]
    out: dict[str, torch.Tensor] = {}
    for key, target in own.items():
        if key in new_keys and key not in state:
            out[key] = target.clone()
            continue
        value = state[key]
        if key in model.grown_inputs or key in model.light_inputs:
            dim, light_start = model.light_inputs.get(key, (0, target.shape[0]))
            base = model.grown_inputs.get(key, light_start)
            # Input-channel segments of the target: [0, base) the plain inputs, [base, light_start)
            # the encoder skip, [light_start, end) the light; the state has the first and those
            # of the others it was trained with, in the same order.
            segments = [(0, base), *([(base, light_start)] if has_skips else []),
                        *([(light_start, target.shape[dim])] if has_light else [])]
            width = sum(b - a for a, b in segments)
            if value.shape[dim] != width or value.dim() != target.dim() or any(
                    value.shape[d] != target.shape[d] for d in range(target.dim()) if d != dim):
                expected = list(target.shape)
                expected[dim] = width
                raise ValueError(f"{key}: shape {tuple(value.shape)}, expected ({', '.join(map(str, expected))})")
            grown = torch.zeros_like(target)
            at = 0
            for a, b in segments:
                grown.narrow(dim, a, b - a).copy_(value.narrow(dim, at, b - a))
                at += b - a
            out[key] = grown
        elif tuple(value.shape) != tuple(target.shape):
            raise ValueError(f"{key}: shape {tuple(value.shape)} does not fit {tuple(target.shape)}")
        else:
            out[key] = value
    return out


def build_generator(config: Mapping[str, Any] | GeneratorConfig | str | None = None) -> SurfaceNetGenerator:
    """Build a generator from a preset name or config dict (see :func:`generator_config`).

    ``build_generator({"name": "compact"})``; ``build_generator({"name": "paper", "input_skips": False})``.
    """
    return SurfaceNetGenerator(generator_config(config))

