"""Block 13: inference merge (SPEC section 7) -> 64 x 64 x 8 u8 vocabulary ids."""
import torch

from . import spec


def forward(logits, cost, p, vocab):
    """logits: 5 x 64 x 64 x 8; cost, p: Nc x 32 x 32 x 4; vocab: a Vocab."""
    y = torch.argmax(logits, dim=0)              # first maximum
    labels = torch.full(y.shape, spec.LABEL_EMPTY, dtype=torch.uint8)
    for k in (1, 2, 3):
        entry = vocab.base_entry(k)
        labels[y == k] = spec.LABEL_UNNAMED if entry is None else entry
    novel = vocab.novel_entries()
    unknown = y == 4
    if novel:
        score = cost[novel] + p[novel]           # n x 32 x 32 x 4
        best = torch.tensor(novel, dtype=torch.long)[torch.argmax(score, dim=0)]
        up = best.repeat_interleave(2, 0).repeat_interleave(2, 1).repeat_interleave(2, 2)
        labels[unknown] = up[unknown].to(torch.uint8)
    else:
        labels[unknown] = spec.LABEL_UNNAMED
    return labels
