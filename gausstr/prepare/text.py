"""``gausstr prepare text``: text prototypes of a prompt vocabulary (CLIP or Talk2DINO).

Usage::

    gausstr prepare text --model clip --model-dir /models/clip-vit-base-patch16 \\
        --out checkpoints/text_proto_embeds_clip.pth [--prompts prompts.yaml]
    gausstr prepare text --model talk2dino --model-dir /models/clip-vit-base-patch16 \\
        --proj-weights /models/talk2dino/vitb_mlp_infonce.pth --out text_proto_talk2dino.pth

``--prompts`` YAML: a list of prompt strings, ``{prompts: [...]}``, or a vocabulary file of
``{label, prompts}`` groups (:meth:`gausstr.vocab.Vocabulary.from_yaml`; its prompts in
group order). Default: the reference's 21 prompts (:data:`gausstr.classes.DEFAULT_PROMPTS`).

Text encoder: transformers' ``CLIPModel`` + ``CLIPTokenizer`` from the local directory
``--model-dir`` (``save_pretrained`` layout; nothing is downloaded). Each prompt is filled into
every ``--template`` (default ``"{}"``: the bare class name, as the reference); the CLIP text
embeddings (``get_text_features``, after the text projection) are averaged over the templates.

* ``clip``: the averaged embedding, L2-normalised -> ``[K, D_clip]`` (512 for ViT-B/16).
* ``talk2dino``: Talk2DINO's text-side projection (its ``ProjectionLayer.project_clip_txt``:
  ``linear_layer`` CLIP -> DINO width, then for each of ``hidden_layers.N`` an activation
  (tanh by default, ``--proj-act``) and the linear layer), then L2-normalised -> ``[K, 768]``.
  Its released weights file is a state dict with ``linear_layer.{weight,bias}`` and
  ``hidden_layers.N.{weight,bias}`` (older files: ``linear_layer2.*``); widths are read from it.
  Keys of the image side (``attn_weights``, ``weight_layer*``) are ignored.

Written with :func:`gausstr.vocab.save_prototypes`: ``{"prototypes": [K, C] float32,
"prompts": [...], "model": "..."}``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from ..errors import GausstrError
from . import plain_help

__all__ = ["main", "read_prompts", "encode_clip", "Talk2DINOProjection", "load_projection"]


def read_prompts(path: str | None) -> list[str]:
    """Prompt strings from a YAML file (see the module docstring); None -> the defaults."""
    if not path:
        from ..classes import DEFAULT_PROMPTS

        return list(DEFAULT_PROMPTS)
    from ..config import load_yaml_file

    p = Path(path)
    if not p.is_file():
        raise GausstrError(f"--prompts file {p} not found")
    data = load_yaml_file(p, "--prompts file")
    if isinstance(data, dict) and "prompts" in data and "groups" not in data:
        data = data["prompts"]
    if isinstance(data, list) and all(isinstance(s, str) for s in data) and \
            not any("=" in s for s in data):
        prompts = [s.strip() for s in data if s.strip()]
    else:
        from ..vocab import Vocabulary

        prompts = list(Vocabulary.from_yaml(p).prompts)
    if not prompts:
        raise GausstrError(f"--prompts file {p} holds no prompts")
    if len({s.lower() for s in prompts}) != len(prompts):
        raise GausstrError(f"--prompts file {p} repeats a prompt")
    return prompts


def _load_clip(model_dir: str | None):
    if not model_dir:
        raise GausstrError("prepare text needs --model-dir: a local CLIP directory for "
                           "transformers (on a machine with internet: `CLIPModel.from_pretrained("
                           "'openai/clip-vit-base-patch16').save_pretrained(DIR)` and the same "
                           "for CLIPTokenizer; copy DIR here)")
    d = Path(model_dir)
    if not (d / "config.json").is_file():
        raise GausstrError(f"--model-dir {d} has no config.json (not a transformers "
                           f"save_pretrained directory of a CLIP model)")
    try:
        from transformers import CLIPModel, CLIPTokenizer
    except ImportError:
        raise GausstrError("prepare text needs the 'transformers' package "
                           "(pip install transformers)") from None
    try:
        model = CLIPModel.from_pretrained(str(d), local_files_only=True)
        tok = CLIPTokenizer.from_pretrained(str(d), local_files_only=True)
    except OSError as e:
        raise GausstrError(f"cannot load CLIP from {d}: {e}") from None
    return model.eval(), tok


def encode_clip(model, tokenizer, prompts, templates=("{}",), device: str = "cpu",
                batch_size: int = 64):
    """Mean over ``templates`` of CLIP text embeddings: ``[K, D]`` float32 (not normalised)."""
    import torch

    model = model.to(device)
    K, T = len(prompts), len(templates)
    texts = [t.format(p) for p in prompts for t in templates]
    outs = []
    with torch.no_grad():
        for i in range(0, len(texts), batch_size):
            enc = tokenizer(texts[i:i + batch_size], padding=True, truncation=True,
                            return_tensors="pt").to(device)
            f = model.get_text_features(input_ids=enc["input_ids"],
                                        attention_mask=enc["attention_mask"])
            if not torch.is_tensor(f):  # some versions return a model output
                te = getattr(f, "text_embeds", None)
                f = te if te is not None else f.pooler_output
            outs.append(f.float())
    return torch.cat(outs).reshape(K, T, -1).mean(1).cpu()


class Talk2DINOProjection:
    """Talk2DINO's text projection: ``x -> L0(x)``, then ``act, L_n`` for each hidden layer.

    ``weights``/``biases``: per linear layer, ``[out, in]`` / ``[out]`` tensors."""

    def __init__(self, weights, biases, act: str = "tanh"):
        import torch

        acts = {"tanh": torch.tanh, "relu": torch.relu, "sigmoid": torch.sigmoid,
                "none": lambda x: x}
        if act not in acts:
            raise GausstrError(f"--proj-act {act}: one of {', '.join(acts)}")
        self.weights, self.biases, self.act = list(weights), list(biases), acts[act]

    def __call__(self, x):
        """``x [K, D_clip]`` -> ``[K, D_dino]`` (float32)."""
        x = x.float() @ self.weights[0].float().T + self.biases[0].float()
        for w, b in zip(self.weights[1:], self.biases[1:]):
            x = self.act(x) @ w.float().T + b.float()
        return x


def load_projection(path: str | None, act: str = "tanh") -> Talk2DINOProjection:
    """Read a Talk2DINO projection state dict (see the module docstring)."""
    import torch

    if not path:
        raise GausstrError("--model talk2dino needs --proj-weights FILE: the released "
                           "projection weights (lorebianchi98/Talk2DINO, weights/ "
                           "vitb_mlp_infonce.pth for DINOv2 ViT-B)")
    p = Path(path)
    if not p.is_file():
        raise GausstrError(f"Talk2DINO projection weights {p} not found (download them from "
                           f"the Talk2DINO repository's weights/ folder)")
    try:
        sd = torch.load(p, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001
        raise GausstrError(f"cannot read Talk2DINO weights {p}: {e}") from None
    if isinstance(sd, dict) and "state_dict" in sd and isinstance(sd["state_dict"], dict):
        sd = sd["state_dict"]
    sd = {k.removeprefix("proj.").removeprefix("module."): v for k, v in sd.items()}
    if "linear_layer2.weight" in sd:  # old checkpoints, as Talk2DINO's load_state_dict
        sd["hidden_layers.0.weight"] = sd.pop("linear_layer2.weight")
        sd["hidden_layers.0.bias"] = sd.pop("linear_layer2.bias")
    if "linear_layer.weight" not in sd:
        raise GausstrError(f"{p} is not a Talk2DINO projection state dict (no "
                           f"'linear_layer.weight'; keys: {sorted(sd)[:6]})")
    ws, bs = [sd["linear_layer.weight"]], [sd["linear_layer.bias"]]
    n = 0
    while f"hidden_layers.{n}.weight" in sd:
        ws.append(sd[f"hidden_layers.{n}.weight"])
        bs.append(sd[f"hidden_layers.{n}.bias"])
        n += 1
    for a, b in zip(ws[:-1], ws[1:]):
        if b.shape[1] != a.shape[0]:
            raise GausstrError(f"{p}: projection layer widths do not chain "
                               f"({tuple(a.shape)} then {tuple(b.shape)})")
    return Talk2DINOProjection(ws, bs, act)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="gausstr prepare text", description=plain_help(__doc__))
    p.add_argument("--prompts", default=None, help="YAML of prompts (default: the 21 of "
                                                   "the reference)")
    p.add_argument("--model", required=True, choices=["clip", "talk2dino"],
                   help="text encoder: clip (FeatUp preset) or talk2dino (CLIP + the Talk2DINO "
                        "projection, Talk2DINO preset)")
    p.add_argument("--model-dir", default=None, help="local transformers CLIP directory")
    p.add_argument("--proj-weights", default=None, help="Talk2DINO projection state dict")
    p.add_argument("--proj-act", default="tanh", help="Talk2DINO activation (default tanh)")
    p.add_argument("--template", action="append", default=None,
                   help="prompt template with {} (repeatable; averaged; default '{}')")
    p.add_argument("--out", required=True, help="output .pt file")
    p.add_argument("--device", default=None, help="cuda | cpu (default: cuda when available)")
    return p


def main(argv: list[str]) -> int:
    import sys

    import torch.nn.functional as F

    from ..vocab import save_prototypes
    from .common import pick_device

    args = build_parser().parse_args(argv)
    templates = args.template or ["{}"]
    for t in templates:
        if "{}" not in t:
            raise GausstrError(f"--template '{t}' has no '{{}}' for the prompt")
    prompts = read_prompts(args.prompts)
    proj = load_projection(args.proj_weights, args.proj_act) if args.model == "talk2dino" \
        else None
    model, tok = _load_clip(args.model_dir)
    emb = encode_clip(model, tok, prompts, templates, pick_device(args.device))
    if proj is not None:
        if proj.weights[0].shape[1] != emb.shape[1]:
            raise GausstrError(f"Talk2DINO projection expects {proj.weights[0].shape[1]}-d CLIP "
                               f"embeddings, the CLIP in {args.model_dir} gives {emb.shape[1]}-d")
        emb = proj(emb)
    protos = F.normalize(emb.float(), dim=-1)
    name = args.model if args.model_dir is None else f"{args.model}:{Path(args.model_dir).name}"
    save_prototypes(args.out, protos, prompts, name)
    print(f"prepare text: {len(prompts)} prompts x {protos.shape[1]} ({name}, templates "
          f"{templates}) -> {args.out}", file=sys.stderr)
    return 0
