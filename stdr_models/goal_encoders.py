"""VIP and LIV image encoders, built as the official code builds them and loaded from the official
checkpoint files without the official packages (they pin hydra-core 1.1.1, which does not import
on Python >= 3.11).

- VIP (Ma et al. 2022, facebookresearch/vip): torchvision ResNet-50 whose `fc` is a Linear(2048,
  1024); frames in [0, 255] are scaled to [0, 1], resized (shorter side 256), centre-cropped to
  224 and ImageNet-normalised inside the module. Weights: `model.pt` from
  https://pytorch.s3.amazonaws.com/models/rl/vip/model.pt (what `vip.load_vip()` fetches into
  ~/.vip/resnet50/); its state dict is under "vip", saved from a DataParallel, so keys read
  `module.convnet.*`.
- LIV (Ma et al. 2023, penn-pal-lab/LIV): OpenAI CLIP RN50 (QuickGELU; open_clip builds the same
  module tree and key names), CLIP's resize/centre-crop 224 + CLIP normalisation. Weights: the
  `model.pt` that `liv.load_liv()` downloads from Google Drive (id 1l1ufzVLxpE5BK7JY6ZnVBljVzmK5c4P3)
  into ~/.liv/resnet50/; state dict under "liv", keys `module.model.*`. LIV also embeds text.

Random initialisation only when asked for (`random_init=True`), never as a fallback.
"""

from __future__ import annotations

from pathlib import Path

import torch
from torch import Tensor, nn

GOAL_METHODS = ("vip", "liv")
DEFAULT_WEIGHTS = {"vip": Path("~/.vip/resnet50/model.pt"), "liv": Path("~/.liv/resnet50/model.pt")}
WEIGHTS_HELP = {
    "vip": "https://pytorch.s3.amazonaws.com/models/rl/vip/model.pt",
    "liv": "https://drive.google.com/uc?id=1l1ufzVLxpE5BK7JY6ZnVBljVzmK5c4P3",
}
STATE_KEYS = {"vip": ("vip", "module."), "liv": ("liv", "module.model.")}
IMAGENET = ((0.485, 0.456, 0.406), (0.229, 0.224, 0.225))
CLIP = ((0.48145466, 0.4578275, 0.40821073), (0.26862954, 0.26130258, 0.27577711))


class WeightsUnavailable(FileNotFoundError):
    pass


def _preprocess(frames: Tensor, resize: int, crop: int, mean, std) -> Tensor:
    """uint8 (N, H, W, 3) -> normalised float (N, 3, crop, crop), as the official transforms do."""
    from torchvision.transforms import v2 as T

    x = frames.permute(0, 3, 1, 2).float().div(255.0)
    x = T.functional.resize(x, resize, antialias=True)
    x = T.functional.center_crop(x, crop)
    return T.functional.normalize(x, mean, std)


def official_state_dict(method: str, path: str | Path) -> dict[str, Tensor]:
    """The encoder's weights from an official checkpoint file, with the DataParallel prefix removed."""
    key, prefix = STATE_KEYS[method]
    path = Path(path).expanduser()
    if not path.exists():
        raise WeightsUnavailable(f"{method.upper()} weights not found at {path}; download them from "
                                 f"{WEIGHTS_HELP[method]} (the official package puts them in "
                                 f"{DEFAULT_WEIGHTS[method]}) and pass --weights, or ask for random_init")
    ckpt = torch.load(path, map_location="cpu", weights_only=False)
    if key not in ckpt:
        raise ValueError(f"{path}: not an official {method.upper()} checkpoint (no {key!r} entry; has "
                         f"{sorted(ckpt)[:5]})")
    state = ckpt[key]
    bad = [k for k in state if not k.startswith(prefix)]
    if bad:
        raise ValueError(f"{path}: expected keys starting with {prefix!r}, found e.g. {bad[:3]}")
    return {k[len(prefix):]: v for k, v in state.items()}


class VIPEncoder(nn.Module):
    """VIP's ResNet-50 + Linear(2048, 1024) representation; frames uint8 (N, H, W, 3) -> (N, 1024)."""

    dim = 1024

    def __init__(self) -> None:
        super().__init__()
        import torchvision

        self.convnet = torchvision.models.resnet50(weights=None)
        self.convnet.fc = nn.Linear(2048, self.dim)

    def forward(self, frames: Tensor) -> Tensor:
        return self.convnet(_preprocess(frames.to(self.convnet.fc.weight.device), 256, 224, *IMAGENET))


class LIVEncoder(nn.Module):
    """LIV's CLIP RN50; frames uint8 (N, H, W, 3) -> (N, 1024); `encode_text(list of str)` -> (N, 1024)."""

    dim = 1024

    def __init__(self) -> None:
        super().__init__()
        import open_clip

        self.model = open_clip.create_model("RN50-quickgelu", pretrained=None)
        self._tokenizer = open_clip.get_tokenizer("RN50-quickgelu")

    def forward(self, frames: Tensor) -> Tensor:
        device = self.model.logit_scale.device
        return self.model.encode_image(_preprocess(frames.to(device), 224, 224, *CLIP))

    def encode_text(self, texts: list[str]) -> Tensor:
        return self.model.encode_text(self._tokenizer(texts).to(self.model.logit_scale.device))


def build_goal_encoder(method: str, *, weights: str | Path | None = None, random_init: bool = False,
                       seed: int = 0) -> nn.Module:
    """A frozen VIP or LIV encoder from the official weights (or, explicitly, random ones)."""
    if method not in GOAL_METHODS:
        raise ValueError(f"unknown method {method!r}; choose one of {', '.join(GOAL_METHODS)}")
    with torch.random.fork_rng():
        torch.manual_seed(seed)  # a random trunk is reproducible from its seed
        import logging

        logging.getLogger().disabled, was = True, logging.getLogger().disabled  # open_clip warns on random init
        try:
            enc = VIPEncoder() if method == "vip" else LIVEncoder()
        finally:
            logging.getLogger().disabled = was
    if not random_init:
        target = enc if method == "vip" else enc.model
        target.load_state_dict(official_state_dict(method, weights or DEFAULT_WEIGHTS[method]), strict=True)
    enc.requires_grad_(False)
    return enc.eval()
