"""Loading and saving CLIP weights.

A weights *spec* is one of:

- ``"synthetic_v2"`` (the default, :data:`DEFAULT_CLIP_SPEC`): the small CLIP trained on the
  synthetic world of per-category furniture (mesh version 2), shipped as
  ``assets/clip/synthetic_clip_v2.pt``; ``"synthetic"``: its version 1, trained on the box
  furniture of mesh version 1, ``assets/clip/synthetic_clip.pt`` (what the checkpoints trained
  against version 1 record; see :func:`synthetic_clip_path`);
- ``"random"`` or ``"random:ARCH"``: random weights of the synthetic config or of an open_clip
  architecture (only when asked for explicitly; for tests);
- ``"ARCH:TAG"``, an open_clip pretrained tag such as ``"ViT-B-32:openai"``: taken from the
  Hugging Face / open_clip cache, or downloaded where a network is reachable; otherwise a clear
  :class:`ClipWeightsUnavailableError` within seconds (never a hang);
- a local checkpoint file: this package's checkpoint format (model name ``"clip"``, written by
  :func:`save_clip`) or a raw open_clip ``state_dict`` (architecture inferred from the tensor
  shapes, assuming head width 64 and GELU), or ``"ARCH:/path/to/file.pt"`` to name the
  open_clip architecture of a raw state dict.
"""

from __future__ import annotations

import copy
import logging
import math
import os
import re
import socket
import threading
import urllib.parse
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import open_clip
import torch
from torch import nn

from hnr_taichi.assets import ASSETS_ENV, assets_dir
from hnr_taichi.checkpoint import is_checkpoint_file, load_checkpoint, save_checkpoint
from hnr_taichi.clip.configs import SYNTHETIC_CLIP_CONFIG, build_clip_model, synthetic_clip_config

__all__ = [
    "CLIP_MODEL_NAME",
    "DEFAULT_CLIP_SPEC",
    "SYNTHETIC_SPECS",
    "ClipWeightsUnavailableError",
    "LoadedClip",
    "synthetic_clip_path",
    "load_clip",
    "random_clip",
    "save_clip",
    "infer_clip_config",
]

logger = logging.getLogger(__name__)

CLIP_MODEL_NAME = "clip"  # model_name of CLIP checkpoints in hnr_taichi.checkpoint's format
#: the shipped synthetic CLIPs by spec, inside the assets folder
SYNTHETIC_SPECS = {
    "synthetic": Path("clip") / "synthetic_clip.pt",
    "synthetic_v2": Path("clip") / "synthetic_clip_v2.pt",
}
DEFAULT_CLIP_SPEC = "synthetic_v2"  # the spec every command defaults to
_PROBE_TIMEOUT_S = 5.0
_DEFAULT_PREPROCESS = {
    "mean": tuple(open_clip.OPENAI_DATASET_MEAN),
    "std": tuple(open_clip.OPENAI_DATASET_STD),
    "interpolation": "bicubic",
}
_PREPROCESS_KEYS = ("mean", "std", "interpolation", "resize_mode")


class ClipWeightsUnavailableError(RuntimeError):
    """Pretrained weights are neither in the local cache nor downloadable from here."""


@dataclass(frozen=True)
class LoadedClip:
    """An open_clip model (eval mode), its tokenizer and preprocessing, and where it came from.

    Attributes:
        model: the open_clip ``CLIP`` / ``CustomTextCLIP``.
        tokenizer: ``tokenizer(list_of_str) -> LongTensor [n_texts, context_length]``.
        preprocess: ``{"mean": (r, g, b), "std": (r, g, b), "interpolation": str}``.
        spec: the spec it was loaded from.
        source: a human-readable description (file path, cache path, "random ...").
        config: the open_clip model config dict where known, else None.
    """

    model: nn.Module
    tokenizer: Callable[..., torch.Tensor]
    preprocess: dict[str, Any]
    spec: str
    source: str
    config: dict[str, Any] | None = None


def synthetic_clip_path(spec: str = "synthetic") -> Path:
    """Where a shipped synthetic CLIP checkpoint lives: ``assets/clip/synthetic_clip.pt`` for
    ``"synthetic"`` (version 1), ``assets/clip/synthetic_clip_v2.pt`` for ``"synthetic_v2"``."""
    if spec not in SYNTHETIC_SPECS:
        raise ValueError(f"spec: expected one of {sorted(SYNTHETIC_SPECS)}, got {spec!r}")
    return assets_dir() / SYNTHETIC_SPECS[spec]


def load_clip(
    spec: str = DEFAULT_CLIP_SPEC, device: str | torch.device = "cpu", *, seed: int = 0
) -> LoadedClip:
    """Load CLIP weights from a spec (see the module docstring for the forms).

    Args:
        spec: ``"synthetic_v2"``, ``"synthetic"``, ``"random"``, ``"random:ARCH"``,
            ``"ARCH:TAG"``, a checkpoint path or ``"ARCH:PATH"``.
        device: torch device for the model.
        seed: seed of the random weights (``"random"`` specs only; the global RNG is untouched).

    Raises:
        TypeError: ``spec`` is not a str.
        ValueError: unknown spec, architecture or pretrained tag (the message lists the known
            ones); a checkpoint that is unreadable, of another model, or does not fit.
        FileNotFoundError: a checkpoint file (or the shipped synthetic CLIP) is missing.
        ClipWeightsUnavailableError: a pretrained tag's weights are not cached and cannot be
            downloaded from here.
    """
    if not isinstance(spec, str):
        raise TypeError(f"spec must be a str, got {type(spec).__name__}: {spec!r}")
    spec = spec.strip()
    if not spec:
        raise ValueError("spec must be a non-empty str, got ''")
    if spec in SYNTHETIC_SPECS:
        return _load_synthetic(device, spec)
    if spec == "random":
        return random_clip(device=device, seed=seed)
    if spec.startswith("random:"):
        return _random_arch(spec.split(":", 1)[1], device, seed)
    if spec.startswith(("hf-hub:", "local-dir:")):
        raise ValueError(
            f"spec {spec!r}: open_clip 'hf-hub:' / 'local-dir:' names are not supported; use "
            f"'ARCH:TAG' (e.g. 'ViT-B-32:openai'), 'ARCH:/path/to/weights' or a checkpoint path"
        )
    arch_prefixed = ":" in spec and spec.split(":", 1)[0] in open_clip.list_models()
    if not arch_prefixed and _looks_like_path(spec):
        return _load_local(Path(spec).expanduser(), device, spec=spec)
    if ":" in spec:
        arch, tag = spec.split(":", 1)
        _check_arch(arch, spec)
        if open_clip.is_pretrained_cfg(arch, tag):
            return _load_pretrained(arch, tag, device, spec)
        if _looks_like_path(tag) or Path(tag).expanduser().exists():
            return _load_arch_file(arch, Path(tag).expanduser(), device, spec)
        known = open_clip.list_pretrained_tags_by_model(arch)
        raise ValueError(
            f"spec {spec!r}: unknown pretrained tag {tag!r} for open_clip architecture "
            f"{arch!r}; known tags: {known}"
        )
    if spec in open_clip.list_models():
        raise ValueError(
            f"spec {spec!r} names an architecture but no weights; use 'ARCH:TAG' with one of "
            f"{open_clip.list_pretrained_tags_by_model(spec)}, or 'random:{spec}' for random "
            f"weights"
        )
    raise ValueError(
        f"spec must be 'synthetic', 'random', 'random:ARCH', 'ARCH:TAG' (an open_clip "
        f"pretrained tag, e.g. 'ViT-B-32:openai'), or a checkpoint file path; got {spec!r}"
    )


def _looks_like_path(text: str) -> bool:
    return (
        os.sep in text
        or "/" in text
        or text.startswith((".", "~"))
        or bool(re.search(r"\.(pt|pth|bin|ckpt|safetensors)$", text))
    )


def _check_arch(arch: str, spec: str) -> None:
    if arch not in open_clip.list_models():
        vits = [m for m in open_clip.list_models() if m.startswith("ViT-")][:12]
        raise ValueError(
            f"spec {spec!r}: unknown open_clip architecture {arch!r} "
            f"(see open_clip.list_models(); e.g. {vits})"
        )


# ----------------------------------------------------------------------------- synthetic


def _load_synthetic(device: str | torch.device, spec: str = "synthetic") -> LoadedClip:
    path = synthetic_clip_path(spec)
    if not path.is_file():
        raise FileNotFoundError(
            f"the shipped synthetic CLIP checkpoint {str(path)!r} does not exist. Create it by "
            f"training the synthetic CLIP on the synthetic world (scripts/train_synthetic_clip.py, "
            f"which saves with hnr_taichi.clip.save_clip), point ${ASSETS_ENV} at a folder "
            f"holding {SYNTHETIC_SPECS[spec].as_posix()}, or choose other weights: an open_clip "
            f"tag such as "
            f"'ViT-B-32:openai', a checkpoint path, or 'random' (tests only)"
        )
    loaded = _load_local(path, device, spec=spec)
    return loaded


def random_clip(
    config: Mapping[str, Any] | None = None, device: str | torch.device = "cpu", seed: int = 0
) -> LoadedClip:
    """Random weights of an open_clip model config (default: the synthetic CLIP's).

    Deterministic for a given ``seed``; the global RNG state is left as it was.
    """
    cfg = copy.deepcopy(dict(config)) if config is not None else synthetic_clip_config()
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        model = build_clip_model(cfg)
    model = model.to(device).eval()
    preprocess = dict(_DEFAULT_PREPROCESS)
    _set_preprocess(model, preprocess)
    name = "synthetic config" if config is None else "given config"
    return LoadedClip(
        model=model,
        tokenizer=_tokenizer_for(cfg),
        preprocess=preprocess,
        spec="random",
        source=f"random weights ({name}, seed {seed})",
        config=cfg,
    )


def _random_arch(arch: str, device: str | torch.device, seed: int) -> LoadedClip:
    _check_arch(arch, f"random:{arch}")
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        model = open_clip.create_model(arch, pretrained=None, device=device)
    return _wrap_created(model.eval(), arch, f"random:{arch}", f"random weights ({arch})")


def _tokenizer_for(cfg: Mapping[str, Any]) -> Callable[..., torch.Tensor]:
    text_cfg = cfg.get("text_cfg", {})
    if text_cfg.get("hf_tokenizer_name") or text_cfg.get("hf_model_name"):
        raise ValueError(
            "only CLIP-BPE (open_clip.SimpleTokenizer) text towers are supported for "
            f"configs given as dicts; got text_cfg {text_cfg}"
        )
    return open_clip.SimpleTokenizer(context_length=int(text_cfg.get("context_length", 77)))


def _set_preprocess(model: nn.Module, preprocess: Mapping[str, Any]) -> None:
    visual = model.visual
    full = {
        "size": tuple(getattr(visual, "image_size", (224, 224))),
        "mode": "RGB",
        "mean": tuple(preprocess["mean"]),
        "std": tuple(preprocess["std"]),
        "interpolation": preprocess.get("interpolation", "bicubic"),
        "resize_mode": preprocess.get("resize_mode", "shortest"),
        "fill_color": 0,
    }
    open_clip.set_model_preprocess_cfg(model, full)


def _preprocess_of(model: nn.Module) -> dict[str, Any]:
    cfg = dict(open_clip.get_model_preprocess_cfg(model) or {})
    out = dict(_DEFAULT_PREPROCESS)
    for key in _PREPROCESS_KEYS:
        if key in cfg and cfg[key] is not None:
            out[key] = tuple(cfg[key]) if key in ("mean", "std") else cfg[key]
    return out


def _wrap_created(model: nn.Module, arch: str, spec: str, source: str) -> LoadedClip:
    try:
        tokenizer = open_clip.get_tokenizer(arch)
    except Exception as error:  # noqa: BLE001 - hf tokenizers may need a network
        raise ClipWeightsUnavailableError(
            f"spec {spec!r}: the tokenizer of {arch!r} cannot be loaded here ({error})"
        ) from error
    return LoadedClip(
        model=model,
        tokenizer=tokenizer,
        preprocess=_preprocess_of(model),
        spec=spec,
        source=source,
        config=open_clip.get_model_config(arch),
    )


# ----------------------------------------------------------------------------- pretrained


def _offline() -> bool:
    flags = (os.environ.get(name, "") for name in ("HF_HUB_OFFLINE", "HNR_TAICHI_OFFLINE"))
    return any(flag.strip().lower() in ("1", "true", "yes", "on") for flag in flags)


def _hf_candidates(filename: str) -> list[str]:
    names = []
    if filename == "open_clip_pytorch_model.bin":
        names.append("open_clip_model.safetensors")
    elif filename.endswith((".bin", ".pth")):
        names.append(filename[:-4] + ".safetensors")
    names.append(filename)
    return names


def _cached_pretrained_file(cfg: Mapping[str, Any]) -> tuple[str | None, list[str]]:
    """(cached file or None, the places looked at)."""
    looked: list[str] = []
    if cfg.get("file"):
        looked.append(str(cfg["file"]))
        if os.path.isfile(cfg["file"]):
            return str(cfg["file"]), looked
    hf_hub = cfg.get("hf_hub", "")
    if hf_hub:
        try:
            from huggingface_hub import try_to_load_from_cache
        except ImportError:  # pragma: no cover - huggingface_hub is an open_clip dependency
            try_to_load_from_cache = None
        model_id, filename = os.path.split(hf_hub)
        for name in _hf_candidates(filename or "open_clip_pytorch_model.bin"):
            looked.append(f"Hugging Face cache {model_id}/{name}")
            if try_to_load_from_cache is None:
                continue
            found = try_to_load_from_cache(repo_id=model_id, filename=name)
            if isinstance(found, str) and os.path.isfile(found):
                return found, looked
    url = cfg.get("url", "")
    if url:
        target = os.path.join(os.path.expanduser("~/.cache/clip"), os.path.basename(url))
        looked.append(target)
        if os.path.isfile(target):
            return target, looked
    return None, looked


def _reachable(host: str, port: int = 443, timeout: float = _PROBE_TIMEOUT_S) -> bool:
    """Whether a TCP connection to host:port opens within ``timeout`` (DNS included)."""
    outcome: list[bool] = []

    def probe() -> None:
        try:
            with socket.create_connection((host, port), timeout=timeout):
                outcome.append(True)
        except OSError:
            outcome.append(False)

    thread = threading.Thread(target=probe, daemon=True)
    thread.start()
    thread.join(timeout + 1.0)
    return bool(outcome and outcome[0])


def _download_hosts(cfg: Mapping[str, Any]) -> list[str]:
    hosts = []
    if cfg.get("hf_hub"):
        endpoint = os.environ.get("HF_ENDPOINT", "https://huggingface.co")
        hosts.append(urllib.parse.urlparse(endpoint).hostname or "huggingface.co")
    if cfg.get("url"):
        hosts.append(urllib.parse.urlparse(cfg["url"]).hostname or "")
    return [h for h in hosts if h]


def _load_pretrained(arch: str, tag: str, device: str | torch.device, spec: str) -> LoadedClip:
    cfg = open_clip.get_pretrained_cfg(arch, tag)
    cached, looked = _cached_pretrained_file(cfg)
    if cached is not None:
        logger.info("loading %s from the cache: %s", spec, cached)
        force_pp = {k: cfg[k] for k in _PREPROCESS_KEYS if k in cfg}
        try:
            model = open_clip.create_model(
                arch,
                pretrained=cached,
                device=device,
                force_quick_gelu=bool(cfg.get("quick_gelu", False)),
                force_preprocess_cfg=force_pp,
            )
        except Exception as error:  # noqa: BLE001
            raise ValueError(
                f"spec {spec!r}: the cached weights file {cached!r} cannot be loaded ({error})"
            ) from error
        return _wrap_created(model.eval(), arch, spec, cached)

    hint = (
        f'Fetch them once on a machine with a network (python -c "import open_clip; '
        f"open_clip.create_model('{arch}', pretrained='{tag}')\") and copy the cache, or pass a "
        f"local checkpoint path, or use the shipped 'synthetic' CLIP"
    )
    if _offline():
        raise ClipWeightsUnavailableError(
            f"spec {spec!r}: the weights are not in the local cache (looked at {looked}) and "
            f"offline mode is on (HF_HUB_OFFLINE / HNR_TAICHI_OFFLINE). {hint}"
        )
    behind_proxy = any(os.environ.get(v) for v in ("HTTPS_PROXY", "https_proxy", "ALL_PROXY"))
    if not behind_proxy:
        for host in _download_hosts(cfg):
            if not _reachable(host):
                raise ClipWeightsUnavailableError(
                    f"spec {spec!r}: the weights are not in the local cache (looked at {looked}) "
                    f"and {host} cannot be reached from here within {_PROBE_TIMEOUT_S:.0f} s. "
                    f"{hint}"
                )
    logger.info("downloading %s with open_clip", spec)
    try:
        model = open_clip.create_model(arch, pretrained=tag, device=device)
    except Exception as error:  # noqa: BLE001 - open_clip wraps download failures variously
        raise ClipWeightsUnavailableError(
            f"spec {spec!r}: downloading the weights failed ({error}). {hint}"
        ) from error
    return _wrap_created(model.eval(), arch, spec, f"open_clip pretrained {arch}:{tag}")


# ----------------------------------------------------------------------------- local files


def _load_arch_file(arch: str, path: Path, device: str | torch.device, spec: str) -> LoadedClip:
    if not path.is_file():
        raise FileNotFoundError(f"spec {spec!r}: checkpoint file {str(path)!r} does not exist")
    if is_checkpoint_file(path):  # this package's format carries its own config
        return _load_local(path, device, spec=spec)
    try:
        model = open_clip.create_model(arch, pretrained=str(path), device=device)
    except Exception as error:  # noqa: BLE001
        raise ValueError(
            f"checkpoint file {str(path)!r} cannot be loaded as open_clip {arch!r}: {error}"
        ) from error
    return _wrap_created(model.eval(), arch, spec, str(path))


def _read_raw_state_dict(path: Path) -> dict[str, torch.Tensor]:
    try:
        if path.suffix == ".safetensors":
            from safetensors.torch import load_file

            obj: Any = load_file(str(path), device="cpu")
        else:
            obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as error:  # noqa: BLE001 - any failure: unreadable file
        raise ValueError(
            f"checkpoint file {str(path)!r} is unreadable: neither an hnr_taichi checkpoint nor "
            f"a torch / safetensors open_clip state_dict ({type(error).__name__}: "
            f"{str(error).splitlines()[0] if str(error) else ''})"
        ) from error
    if isinstance(obj, Mapping) and "state_dict" in obj and isinstance(obj["state_dict"], Mapping):
        obj = obj["state_dict"]
    if not isinstance(obj, Mapping) or not obj:
        raise ValueError(
            f"checkpoint file {str(path)!r} does not hold a state_dict (got {type(obj).__name__})"
        )
    state = dict(obj)
    if all(k.startswith("module.") for k in state):
        state = {k[len("module.") :]: v for k, v in state.items()}
    if not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise ValueError(f"checkpoint file {str(path)!r}: the state_dict has non-tensor values")
    return state


def _count_blocks(state: Mapping[str, torch.Tensor], prefix: str) -> int:
    pattern = re.compile(re.escape(prefix) + r"(\d+)\.")
    found = {int(m.group(1)) for k in state if (m := pattern.match(k))}
    return max(found) + 1 if found else 0


def infer_clip_config(state: Mapping[str, torch.Tensor], quick_gelu: bool = False) -> dict:
    """Infer an open_clip ViT ``CLIP`` config from a state_dict's tensor shapes.

    Heads are not visible in the shapes: head width 64 is assumed (as in every OpenAI / open_clip
    ViT). The activation is not visible either: GELU unless ``quick_gelu``.

    Raises:
        ValueError: the state_dict is not an open_clip ViT CLIP (missing keys).
    """
    needed = (
        "visual.conv1.weight",
        "visual.positional_embedding",
        "visual.proj",
        "token_embedding.weight",
        "positional_embedding",
    )
    missing = [k for k in needed if k not in state]
    if missing:
        raise ValueError(
            f"state_dict is not an open_clip ViT CLIP: missing {missing} "
            f"(for other architectures use the spec 'ARCH:/path/to/file')"
        )
    conv = state["visual.conv1.weight"]
    width, patch = int(conv.shape[0]), int(conv.shape[-1])
    n_pos = int(state["visual.positional_embedding"].shape[0])
    grid = math.isqrt(n_pos - 1)
    if grid * grid != n_pos - 1:
        raise ValueError(f"state_dict: {n_pos - 1} patch positions is not a square grid")
    v_layers = _count_blocks(state, "visual.transformer.resblocks.")
    fc = state.get("visual.transformer.resblocks.0.mlp.c_fc.weight")
    vocab, t_width = (int(s) for s in state["token_embedding.weight"].shape)
    t_layers = _count_blocks(state, "transformer.resblocks.")
    t_fc = state.get("transformer.resblocks.0.mlp.c_fc.weight")
    embed_dim = int(state["visual.proj"].shape[1])
    config = {
        "embed_dim": embed_dim,
        "quick_gelu": bool(quick_gelu),
        "vision_cfg": {
            "image_size": grid * patch,
            "patch_size": patch,
            "width": width,
            "layers": v_layers,
            "head_width": 64,
            "mlp_ratio": (fc.shape[0] / width) if fc is not None else 4.0,
        },
        "text_cfg": {
            "context_length": int(state["positional_embedding"].shape[0]),
            "vocab_size": vocab,
            "width": t_width,
            "heads": max(1, t_width // 64),
            "layers": t_layers,
            "mlp_ratio": (t_fc.shape[0] / t_width) if t_fc is not None else 4.0,
        },
    }
    if _same_architecture(config, SYNTHETIC_CLIP_CONFIG):
        return synthetic_clip_config()
    return config


def _same_architecture(a: Mapping[str, Any], b: Mapping[str, Any]) -> bool:
    return a["embed_dim"] == b["embed_dim"] and all(
        a[tower].get(k) == v for tower in ("vision_cfg", "text_cfg") for k, v in b[tower].items()
    )


def _load_state(model: nn.Module, state: Mapping[str, torch.Tensor], path: Path) -> None:
    state = dict(state)
    for key in ("logit_scale", "logit_bias"):
        own = getattr(model, key, None)
        if key in state and own is not None and state[key].ndim != own.ndim:
            state[key] = state[key].reshape(own.shape)
    try:
        result = model.load_state_dict(state, strict=False)
    except RuntimeError as error:
        raise ValueError(
            f"checkpoint file {str(path)!r} does not fit the model: "
            f"{str(error).splitlines()[0]} ..."
        ) from error
    missing = [k for k in result.missing_keys if k != "logit_bias"]
    if missing or result.unexpected_keys:
        raise ValueError(
            f"checkpoint file {str(path)!r} does not fit the model: missing keys "
            f"{missing[:6]}{'...' if len(missing) > 6 else ''}, unexpected keys "
            f"{result.unexpected_keys[:6]}{'...' if len(result.unexpected_keys) > 6 else ''}"
        )


def _load_local(path: Path, device: str | torch.device, spec: str) -> LoadedClip:
    if not path.is_file():
        raise FileNotFoundError(f"CLIP checkpoint file {str(path)!r} does not exist")
    if is_checkpoint_file(path):
        ckpt = load_checkpoint(path, expected_model=CLIP_MODEL_NAME)
        cfg = ckpt.config.get("open_clip_config")
        if not isinstance(cfg, Mapping):
            raise ValueError(
                f"checkpoint file {str(path)!r} is a 'clip' checkpoint without an "
                f"open_clip_config in its config"
            )
        state = ckpt.state.get("model")
        if not isinstance(state, Mapping):
            raise ValueError(f"checkpoint file {str(path)!r} has no state['model'] state_dict")
        preprocess = dict(_DEFAULT_PREPROCESS)
        preprocess.update(ckpt.config.get("preprocess") or {})
        cfg = dict(cfg)
    else:
        state = _read_raw_state_dict(path)
        try:
            cfg = infer_clip_config(state)
        except ValueError as error:
            raise ValueError(f"checkpoint file {str(path)!r}: {error}") from error
        preprocess = dict(_DEFAULT_PREPROCESS)
    model = build_clip_model(cfg)
    _load_state(model, state, path)
    model = model.float().to(device).eval()
    _set_preprocess(model, preprocess)
    return LoadedClip(
        model=model,
        tokenizer=_tokenizer_for(cfg),
        preprocess=preprocess,
        spec=spec,
        source=str(path),
        config=cfg,
    )


def save_clip(
    path: str | os.PathLike,
    model: nn.Module,
    config: Mapping[str, Any],
    *,
    preprocess: Mapping[str, Any] | None = None,
    half: bool = True,
    extra: Any = None,
) -> Path:
    """Save an open_clip model in this package's checkpoint format (model name ``"clip"``).

    Args:
        path: target file (written atomically).
        model: the open_clip model.
        config: its open_clip model config dict (e.g. :data:`SYNTHETIC_CLIP_CONFIG`).
        preprocess: ``{"mean", "std", "interpolation"}`` (default: OpenAI CLIP's).
        half: store floating-point tensors as float16 (half the file size; loaded as float32).
        extra: free-form data stored with it (training provenance, accuracy ...).
    """
    if not isinstance(config, Mapping):
        raise TypeError(f"config must be an open_clip model config dict, got {type(config)}")
    state = {}
    for key, value in model.state_dict().items():
        value = value.detach().cpu()
        state[key] = value.half() if half and value.is_floating_point() else value.clone()
    pp = dict(_DEFAULT_PREPROCESS)
    pp.update(dict(preprocess or {}))
    pp = {k: (tuple(v) if isinstance(v, list) else v) for k, v in pp.items()}
    return save_checkpoint(
        path,
        CLIP_MODEL_NAME,
        {"open_clip_config": copy.deepcopy(dict(config)), "preprocess": pp, "half": half},
        {"model": state},
        extra=extra,
    )
