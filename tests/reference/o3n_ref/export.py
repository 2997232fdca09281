"""`export --seed S --out ckpt.safetensors`: a random O3N-tiny checkpoint, batch norm folded
(see params.py for the scaling rule), with the NMA prototypes. The calibration image that
sets the BN statistics is the scene rendered from the same seed."""
import json

import torch
from safetensors.torch import save_file

from . import model, scenes, spec, tables
from .params import Params
from .vocab import Vocab, seeded_text

CLASS_NAMES = list(spec.QUADOCC[1:])


def default_vocab(seed):
    """The six QuadOcc names with seeded stand-in text embeddings (see vocab.seeded_text)."""
    def make(prototypes):
        text = torch.as_tensor(seeded_text(prototypes.numpy(), seed)).to(torch.float32)
        return Vocab.compile(CLASS_NAMES, text.double(), prototypes)
    return make


def export(seed):
    P = Params.fresh(seed)
    image = scenes.render_seed(seed)
    tabs = tables.all_tables(tables.Calibration())
    model.forward(P, image, tabs, default_vocab(seed))
    return P.state_dict()


def save(state, path, seed):
    # One metadata key: safetensors writes its metadata map in hash order, so several keys
    # would make the file's bytes (and its sha256) change from run to run.
    meta = json.dumps({
        "format": "o3n-reference-checkpoint",
        "preset": "tiny",
        "seed": seed,
        "batch_norm": "folded",
        "prototype_rows": CLASS_NAMES,
    }, sort_keys=True)
    save_file(state, str(path), metadata={"o3n": meta})


def load(path, dtype=torch.float64):
    from safetensors.torch import load_file
    return Params.load(load_file(str(path)), dtype)


def export_order(tensors):
    """Tensor names in forward order (the order the blocks first use them)."""
    P = Params.load({k: torch.as_tensor(v) for k, v in tensors.items()})
    model.forward(P, scenes.render_seed(1), tables.all_tables(tables.Calibration()),
                  default_vocab(0))
    rest = sorted(set(tensors) - set(P.order))
    return P.order + rest
