"""The perception network ``p_hat``: a small residual network and three heads.

The network reads a camera image ``zeta = q(x)`` (``(N, H, W, 3)`` uint8) and returns
the vehicle's position in continuous pixel coordinates ``(u, v)`` (the
:class:`~percopt_cli.world.scene.Camera` convention: integer values are pixel centres), which
the camera's affine map turns into metres. Every head produces that same output, so
training, metrics and the estimator have one code path:

``cells``
    The paper's choice (Cothren et al. 2023, Sec. 5): a classifier over the dataset's
    road cells; the estimate is the probability-weighted mean of the cell centres,
    ``p_hat = sum_c softmax(l)_c centre_c``. Its error is limited by the cell size.
``regress``
    Global average pooling and a linear layer: ``(u, v)`` directly.
``heatmap``
    A spatial soft-argmax over a feature map with a per-location sub-cell offset:
    ``p_hat = sum_ij softmax(h)_ij (c_ij + s o_ij)``, ``c_ij`` the location's centre in
    input pixels, ``s`` its stride, ``o_ij`` the learned offset. Translation-equivariant,
    so it keeps the sub-pixel information a convolution sees.

Only :mod:`percopt_cli.perception` imports torch.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import torch
from torch import nn

from percopt_cli.core.config import MODEL_PRESETS
from percopt_cli.core.errors import ConfigError

__all__ = [
    "Architecture",
    "PRESETS",
    "HEADS",
    "PerceptionNet",
    "resolve_architecture",
    "build_model",
    "count_parameters",
    "flops_per_image",
    "save_model_dir",
    "load_model_dir",
    "read_model_meta",
    "FORMAT_VERSION",
]


@dataclass(frozen=True)
class Architecture:
    """Everything needed to rebuild the network (stored in ``model.json``).

    Attributes
    ----------
    head : one of :data:`HEADS`.
    width : channels of the first stage; stage ``i`` has ``width * 2**i``.
    depth : residual blocks per stage; every stage after the first halves the resolution.
    stem : one of :data:`STEMS`: ``conv`` (3x3 convolution, stride ``stem_stride`` 1 or 2),
        ``resnet`` (3x3 stride-2 convolution and 2x2 max pool: stride 4, ResNet's stem at
        this scale) or ``patch`` (a ``stem_stride`` x ``stem_stride`` convolution with the
        same stride: a lossless-size patch embedding, fast on a CPU).
    stem_stride : stride of the stem.
    heading : also predict the heading as ``(cos theta, sin theta)``.
    image_size : input images are ``image_size x image_size``.
    n_classes : number of road cells (``cells`` head only; 0 otherwise).
    window : ``heatmap`` head: the soft-argmax runs over the ``(2 w + 1)^2`` locations
        around the heatmap's peak only (0: over the whole map). Absent from model
        directories written before it existed (read as 0).
    """

    head: str
    width: int
    depth: tuple[int, ...]
    stem: str = "conv"
    stem_stride: int = 2
    heading: bool = False
    image_size: int = 64
    n_classes: int = 0
    window: int = 0

    def to_dict(self) -> dict:
        d = asdict(self)
        d["depth"] = list(self.depth)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> Architecture:
        d = dict(d)
        d["depth"] = tuple(int(x) for x in d["depth"])
        return cls(**d)

    @property
    def stride(self) -> int:
        """Total stride of the last feature map relative to the input."""
        return self.stem_stride * 2 ** (len(self.depth) - 1)


# Presets: the architecture fields a named preset fixes (``model.heading`` still applies);
# the config fills them in (core/config.py), so a resolved section already carries them.
PRESETS: dict[str, dict] = {name: {**spec, "depth": tuple(spec["depth"])} for name, spec in MODEL_PRESETS.items()}


def resolve_architecture(model_cfg, image_size: int, n_classes: int) -> Architecture:
    """The :class:`Architecture` a ``model`` config section asks for.

    A named preset fixes head, width, depth and stem stride; ``preset: custom`` takes
    them from the section's fields. ``heading`` always comes from the section.

    Raises
    ------
    ConfigError
        An unknown preset or head, or a ``cells`` head without road cells.
    """
    preset = model_cfg.preset
    if preset != "custom" and preset not in PRESETS:
        raise ConfigError(f"model.preset: unknown preset {preset!r}; expected one of {', '.join([*PRESETS, 'custom'])}")
    spec = {"head": model_cfg.head, "width": model_cfg.width, "depth": tuple(model_cfg.depth),
            "stem": model_cfg.stem, "stem_stride": model_cfg.stem_stride}
    if spec["head"] not in HEADS:
        raise ConfigError(f"model.head: unknown head {spec['head']!r}; expected one of {', '.join(HEADS)}")
    if not spec["depth"] or any(d < 1 for d in spec["depth"]):
        raise ConfigError(f"model.depth: every stage needs at least one block (got {list(spec['depth'])})")
    if spec["stem"] not in STEMS:
        raise ConfigError(f"model.stem: unknown stem {spec['stem']!r}; expected one of {', '.join(STEMS)}")
    allowed = STEMS[spec["stem"]]
    if spec["stem_stride"] not in allowed:
        raise ConfigError(
            f"model.stem_stride: the {spec['stem']} stem takes a stride in {list(allowed)} (got {spec['stem_stride']})"
        )
    if image_size % (spec["stem_stride"] * 2 ** (len(spec["depth"]) - 1)):
        raise ConfigError(
            f"model.depth: {len(spec['depth'])} stages with stem stride {spec['stem_stride']} need an image size "
            f"divisible by {spec['stem_stride'] * 2 ** (len(spec['depth']) - 1)} (camera.size is {image_size})"
        )
    if spec["head"] == "cells" and n_classes < 1:
        raise ConfigError("model.head: 'cells' needs a dataset with road cells (the dataset has none)")
    return Architecture(
        head=spec["head"],
        width=int(spec["width"]),
        depth=tuple(int(d) for d in spec["depth"]),
        stem=spec["stem"],
        stem_stride=int(spec["stem_stride"]),
        heading=bool(model_cfg.heading),
        window=int(getattr(model_cfg, "window", 0)) if spec["head"] == "heatmap" else 0,
        image_size=int(image_size),
        n_classes=int(n_classes) if spec["head"] == "cells" else 0,
    )


# --------------------------------------------------------------------------- body


class BasicBlock(nn.Module):
    """Two 3x3 convolutions with a residual connection (He et al. 2016, ResNet-18's block)."""

    def __init__(self, cin: int, cout: int, stride: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(cin, cout, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(cout)
        self.conv2 = nn.Conv2d(cout, cout, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(cout)
        # Zero-init of the last BN makes every block start as the identity, which trains
        # faster and more stably (Goyal et al. 2017, "Accurate, large minibatch SGD", 5.1).
        nn.init.zeros_(self.bn2.weight)
        self.down = None
        if stride != 1 or cin != cout:
            self.down = nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False), nn.BatchNorm2d(cout))
        self.relu = nn.ReLU(inplace=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        skip = x if self.down is None else self.down(x)
        y = self.relu(self.bn1(self.conv1(x)))
        y = self.bn2(self.conv2(y))
        return self.relu(y + skip)


class ResNetBody(nn.Module):
    """Stem and stages of basic blocks; stage ``i`` has ``width * 2**i`` channels."""

    def __init__(self, arch: Architecture) -> None:
        super().__init__()
        w = arch.width
        if arch.stem == "patch":
            conv = nn.Conv2d(3, w, arch.stem_stride, arch.stem_stride, 0, bias=False)
        else:
            conv = nn.Conv2d(3, w, 3, 1 if arch.stem_stride == 1 else 2, 1, bias=False)
        stem: list[nn.Module] = [conv, nn.BatchNorm2d(w), nn.ReLU(inplace=True)]
        if arch.stem == "resnet":
            stem.append(nn.MaxPool2d(2))
        self.stem = nn.Sequential(*stem)
        stages = []
        cin = w
        for i, n_blocks in enumerate(arch.depth):
            cout = w * 2**i
            blocks = [BasicBlock(cin, cout, 1 if i == 0 else 2)]
            blocks += [BasicBlock(cout, cout, 1) for _ in range(n_blocks - 1)]
            stages.append(nn.Sequential(*blocks))
            cin = cout
        self.stages = nn.Sequential(*stages)
        self.channels = cin

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.stages(self.stem(x))


# --------------------------------------------------------------------------- heads


def _feature_centres(arch: Architecture) -> torch.Tensor:
    """Input-pixel coordinates ``(h*w, 2)`` (u, v) of the last feature map's locations.

    A 3x3 stride-``s`` conv with padding 1 centres output ``j`` on input ``s j``; a 2x2
    max pool on ``2j + 0.5``; an ``s x s`` patch conv on ``s j + (s - 1) / 2``.
    """
    n = arch.image_size // arch.stride
    # (scale, add) of each strided layer, input to output: input coordinate = scale j + add.
    if arch.stem == "patch":
        layers = [(arch.stem_stride, (arch.stem_stride - 1) / 2)]
    elif arch.stem == "resnet":
        layers = [(2, 0.0), (2, 0.5)]
    else:
        layers = [(arch.stem_stride, 0.0)]
    layers += [(2, 0.0)] * (len(arch.depth) - 1)
    pos = torch.arange(n, dtype=torch.float32)
    for scale, add in reversed(layers):
        pos = scale * pos + add
    vv, uu = torch.meshgrid(pos, pos, indexing="ij")
    return torch.stack([uu.reshape(-1), vv.reshape(-1)], dim=-1)


class HeatmapHead(nn.Module):
    """Spatial soft-argmax with sub-cell offsets: ``p = sum softmax(h)_ij (c_ij + s o_ij)``.

    With ``window = w > 0`` the sum runs over the ``(2 w + 1)^2`` locations around the
    peak ``argmax h`` only (softmax renormalized there): a second mode elsewhere -- a red
    car, a bridge's edge -- no longer drags the estimate towards it.
    """

    def __init__(self, arch: Architecture, channels: int) -> None:
        super().__init__()
        self.conv = nn.Conv2d(channels, 3, 1)
        nn.init.zeros_(self.conv.weight)
        nn.init.zeros_(self.conv.bias)
        self.register_buffer("centres", _feature_centres(arch), persistent=False)
        n = arch.image_size // arch.stride
        grid = torch.stack(torch.meshgrid(torch.arange(n), torch.arange(n), indexing="ij"), -1).reshape(-1, 2)  # row, column
        self.stride = float(arch.stride)
        self.window = int(arch.window)
        if self.window:  # neighbours[k, l]: location l lies in the window around location k (one gather per image)
            near = (grid.unsqueeze(0) - grid.unsqueeze(1)).abs().amax(-1) <= self.window
            self.register_buffer("neighbours", near, persistent=False)  # (h*w, h*w) bool

    def forward(self, f: torch.Tensor) -> dict[str, torch.Tensor]:
        out = self.conv(f).flatten(2)  # (N, 3, h*w)
        h = out[:, 0]
        p = torch.softmax(h, dim=-1)  # (N, h*w)
        loc = self.centres.unsqueeze(0) + self.stride * out[:, 1:].transpose(1, 2)  # (N, h*w, 2)
        # "prob", "loc" and "logits" feed the confidence (perception/confidence.py) and the
        # heatmap loss (train.heatmap_loss); unused outputs cost nothing
        res = {"prob": p, "loc": loc, "logits": h}
        if self.window:
            near = self.neighbours[h.argmax(dim=-1)]  # (N, h*w): the window around the peak
            w = torch.softmax(h.masked_fill(~near, float("-inf")), dim=-1)
            res["near"] = near
        else:
            w = p
        res["pixel"] = torch.einsum("nk,nkj->nj", w, loc)
        return res


class RegressHead(nn.Module):
    """Global average pooling and a linear layer to ``(u, v)`` (scaled to the image)."""

    def __init__(self, arch: Architecture, channels: int) -> None:
        super().__init__()
        self.fc = nn.Linear(channels, 2)
        self.half = arch.image_size / 2.0

    def forward(self, f: torch.Tensor) -> dict[str, torch.Tensor]:
        g = f.mean(dim=(2, 3))
        return {"pixel": (self.half - 0.5) + self.half * self.fc(g)}


class CellsHead(nn.Module):
    """The paper's classifier over road cells: ``p = sum_c softmax(l)_c centre_c``."""

    def __init__(self, arch: Architecture, channels: int) -> None:
        super().__init__()
        self.fc = nn.Linear(channels, arch.n_classes)
        # Cell centres in pixels; set from the dataset's cell table (stored in the state dict).
        self.register_buffer("cell_pixels", torch.zeros(arch.n_classes, 2))

    def forward(self, f: torch.Tensor) -> dict[str, torch.Tensor]:
        logits = self.fc(f.mean(dim=(2, 3)))
        p = torch.softmax(logits, dim=-1)
        loc = self.cell_pixels.unsqueeze(0).expand(p.shape[0], -1, -1)
        return {"pixel": p @ self.cell_pixels, "logits": logits, "prob": p, "loc": loc}


STEMS: dict[str, tuple[int, ...]] = {"conv": (1, 2), "resnet": (4,), "patch": (2, 4, 8)}
"""Stem kinds and the strides each takes."""

HEADS: dict[str, type[nn.Module]] = {"cells": CellsHead, "regress": RegressHead, "heatmap": HeatmapHead}


# --------------------------------------------------------------------------- network


class PerceptionNet(nn.Module):
    """``p_hat``: uint8 images ``(N, H, W, 3)`` -> pixel coordinates ``(N, 2)`` (u, v).

    The per-channel normalization ``(x - mean) / std`` is part of the network (buffers
    ``mean``, ``std`` in grey levels), so a caller hands it raw camera images.
    """

    def __init__(self, arch: Architecture) -> None:
        super().__init__()
        self.arch = arch
        self.register_buffer("mean", torch.full((1, 3, 1, 1), 127.5))
        self.register_buffer("std", torch.full((1, 3, 1, 1), 64.0))
        self.body = ResNetBody(arch)
        self.head = HEADS[arch.head](arch, self.body.channels)
        self.heading = nn.Linear(self.body.channels, 2) if arch.heading else None

    def set_normalization(self, mean: np.ndarray, std: np.ndarray) -> None:
        self.mean.copy_(torch.as_tensor(np.asarray(mean, dtype=np.float32)).view(1, 3, 1, 1))
        self.std.copy_(torch.as_tensor(np.asarray(std, dtype=np.float32)).view(1, 3, 1, 1))

    def set_cells(self, cell_pixels: np.ndarray) -> None:
        """Road-cell centres in pixel coordinates ``(C, 2)`` (``cells`` head only)."""
        self.head.cell_pixels.copy_(torch.as_tensor(np.asarray(cell_pixels, dtype=np.float32)))

    def prepare(self, images: torch.Tensor) -> torch.Tensor:
        """uint8 ``(N, H, W, 3)`` -> normalized float ``(N, 3, H, W)``."""
        if images.device.type == "cpu" and images.dtype == torch.uint8:
            # numpy converts uint8 -> float32 several times faster than torch on a CPU.
            x = torch.from_numpy(images.numpy().astype(np.float32)).permute(0, 3, 1, 2)
        else:
            x = images.permute(0, 3, 1, 2).float()
        return torch.addcmul(-self.mean / self.std, x, 1.0 / self.std)

    def forward_float(self, x: torch.Tensor) -> dict[str, torch.Tensor]:
        """Outputs from normalized float images ``(N, 3, H, W)``."""
        f = self.body(x)
        out = self.head(f)
        if self.heading is not None:
            out["heading"] = self.heading(f.mean(dim=(2, 3)))
        return out

    def forward(self, images: torch.Tensor) -> dict[str, torch.Tensor]:
        return self.forward_float(self.prepare(images))


def build_model(arch: Architecture, seed: int = 0) -> PerceptionNet:
    """A freshly initialized network; the same ``seed`` gives the same weights."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        return PerceptionNet(arch)


def count_parameters(model: nn.Module) -> int:
    return int(sum(p.numel() for p in model.parameters()))


def flops_per_image(arch: Architecture) -> int:
    """Multiply-adds x 2 of one forward pass (convolutions and linear layers)."""
    model = PerceptionNet(arch)
    total = 0

    def hook(mod, inp, out):
        nonlocal total
        if isinstance(mod, nn.Conv2d):
            total += 2 * out.numel() * (mod.in_channels // mod.groups) * mod.kernel_size[0] * mod.kernel_size[1]
        elif isinstance(mod, nn.Linear):
            total += 2 * out.numel() * mod.in_features

    hooks = [m.register_forward_hook(hook) for m in model.modules() if isinstance(m, (nn.Conv2d, nn.Linear))]
    with torch.inference_mode():
        model.eval()(torch.zeros(1, arch.image_size, arch.image_size, 3, dtype=torch.uint8))
    for h in hooks:
        h.remove()
    return total



# --------------------------------------------------------------------------- model directory

from percopt_cli.perception.modelfile import FORMAT_VERSION, META_FILE, WEIGHTS_FILE  # noqa: E402 - the format's names


def save_model_dir(directory, model: PerceptionNet, meta: dict) -> None:
    """Write ``model.pt`` (a plain state dict of tensors) and ``model.json`` into ``directory``.

    ``meta`` is stored as given, with ``format_version`` and ``architecture`` set here.
    """
    import json
    from pathlib import Path

    directory = Path(directory)
    state = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    torch.save(state, directory / WEIGHTS_FILE)
    meta = {"format_version": FORMAT_VERSION, "architecture": model.arch.to_dict(), **meta}
    (directory / META_FILE).write_text(json.dumps(meta, indent=1, sort_keys=False) + "\n", encoding="utf-8")


def read_model_meta(directory) -> dict:
    """Read and check ``model.json`` of a model directory (:func:`~percopt_cli.perception.modelfile.read_meta`)."""
    from percopt_cli.perception.modelfile import read_meta

    return read_meta(directory)


def load_model_dir(directory, device: str = "cpu") -> tuple[PerceptionNet, dict]:
    """Rebuild the network of a model directory; returns ``(model in eval mode, meta)``.

    The weights are read with ``torch.load(weights_only=True)``: a file that holds
    anything but tensors and plain containers (a pickled object, code) is refused.

    Raises
    ------
    ModelError
        Incomplete directory, newer format, unreadable or unsafe weights, weights that do
        not match the architecture.
    """
    import pickle
    from pathlib import Path

    from percopt_cli.core.errors import ModelError
    from percopt_cli.perception.modelfile import check_archive, check_fits

    directory = Path(directory)
    meta = read_model_meta(directory)
    try:
        arch = Architecture.from_dict(meta["architecture"])
        if arch.head not in HEADS or arch.stem not in STEMS:
            raise ValueError(f"unknown head {arch.head!r} or stem {arch.stem!r}")
        if arch.image_size % arch.stride:
            raise ValueError(f"image_size {arch.image_size} is not divisible by the stride {arch.stride}")
        check_fits(arch, directory / META_FILE)  # by arithmetic, before a tensor is allocated
        model = PerceptionNet(arch)
    except (TypeError, ValueError, KeyError) as exc:
        raise ModelError(f"{directory / META_FILE}: architecture is invalid ({exc}); retrain the model") from None
    path = directory / WEIGHTS_FILE
    check_archive(path, arch)  # the archive's sizes, before torch reads it
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else "unsupported object"
        raise ModelError(
            f"{path}: refused, the file holds more than tensors (a pickled object that could run code: {first[:120]})"
        ) from None
    except Exception as exc:  # noqa: BLE001 - a corrupt zip or truncated file has many exception types
        raise ModelError(f"{path}: cannot read the weights ({exc.__class__.__name__}); retrain the model") from None
    if not isinstance(state, dict) or not all(isinstance(k, str) and isinstance(v, torch.Tensor) for k, v in state.items()):
        raise ModelError(f"{path}: expected a state dict of tensors; retrain the model")
    want = model.state_dict()
    missing = sorted(set(want) - set(state))
    extra = sorted(set(state) - set(want))
    shapes = [k for k in want if k in state and tuple(state[k].shape) != tuple(want[k].shape)]
    if missing or extra or shapes:
        parts = []
        if missing:
            parts.append(f"missing {', '.join(missing[:3])}{' ...' if len(missing) > 3 else ''}")
        if extra:
            parts.append(f"unexpected {', '.join(extra[:3])}{' ...' if len(extra) > 3 else ''}")
        if shapes:
            k = shapes[0]
            parts.append(f"{k} has shape {list(state[k].shape)}, the architecture needs {list(want[k].shape)}")
        raise ModelError(f"{path}: weights do not match the architecture in {META_FILE} ({'; '.join(parts)})")
    model.load_state_dict(state)
    return model.to(device).eval(), meta
