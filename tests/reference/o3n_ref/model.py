"""The O3N-tiny forward pass (SPEC section 3), returning every block's output by its fixture
name, each asserted against the SPEC table's shape."""
import torch

from . import (b00_input, b01_encoder, b02_decoder, b03_flosp_cube, b04_flosp_cylinder,
               b05_psm, b06_psm_stage2, b07_voxelise, b08_unet, b09_occ_head, b10_distiller,
               b11_cost, b12_oca, b13_merge, spec)

PROTOTYPES = "nma.prototypes"


def make_prototypes(P, V):
    """Export only: the 6 class prototypes (rows follow spec.QUADOCC[1:]) as unit means of V
    over seeded random 2 x 2 x 1 windows of the calibration scene, so that the cost volume
    varies over the scene as a trained model's would."""
    c, X, Y, Z = V.shape
    rows = []
    for _ in range(len(spec.QUADOCC) - 1):
        ix = int(P.rand(1) * (X - 1))
        iy = int(P.rand(1) * (Y - 1))
        iz = int(P.rand(1) * Z)
        m = V[:, ix:ix + 2, iy:iy + 2, iz].reshape(c, -1).mean(dim=1)
        rows.append(m / torch.linalg.vector_norm(m))
    P._new(PROTOTYPES, torch.stack(rows))


def forward(P, image_u8, tables, vocab):
    """vocab: a Vocab, or (export only) a callable prototypes -> Vocab."""
    out = {}
    P.block = "00_input"
    x = b00_input.forward(image_u8, P.dtype)
    out["00_input"] = x
    P.block = "01_encoder"
    feats = b01_encoder.forward(P, x)
    for name, f in zip(("1_2", "1_4", "1_8", "1_16"), feats):
        out[f"01_encoder_{name}"] = f
    P.block = "02_decoder"
    dec = b02_decoder.forward(P, feats)
    for s in (2, 4, 8):
        out[f"02_decoder_1_{s}"] = dec[s]
    P.block = "03_flosp_cube"
    out["03_flosp_cube"] = vc1 = b03_flosp_cube.forward(dec, tables)
    P.block = "04_flosp_cylinder"
    out["04_flosp_cylinder"] = bp1 = b04_flosp_cylinder.forward(P, dec, tables)
    P.block = "05_psm_stage1"
    out["05_psm_stage1"] = s1 = b05_psm.forward(P, bp1)
    P.block = "06_psm_stage2"
    out["06_psm_stage2"] = s2 = b06_psm_stage2.forward(P, s1)
    P.block = "07_voxelise"
    out["07_voxelise_l2"] = phi2 = b07_voxelise.forward(
        P, "vox1", s1, 2 * spec.F3D, 2, tables["p2c_l2_cell"], tables["p2c_l2_slot"])
    out["07_voxelise_l3"] = phi3 = b07_voxelise.forward(
        P, "vox2", s2, 4 * spec.F3D, 1, tables["p2c_l3_cell"], tables["p2c_l3_slot"])
    P.block = "08_unet"
    out["08_unet"] = v3d = b08_unet.forward(P, vc1, phi2, phi3)
    P.block = "09_occupancy_head"
    out["09_occupancy_logits"] = logits = b09_occ_head.forward(P, v3d)
    P.block = "10_distiller"
    out["10_distiller_hidden"] = h = b10_distiller.hidden(P, v3d)
    V = b10_distiller.embed(P, h)
    if P.creating and PROTOTYPES not in P.t:
        make_prototypes(P, V)
    prototypes = P.get(PROTOTYPES, (len(spec.QUADOCC) - 1, spec.EMB))
    if callable(vocab):
        vocab = vocab(prototypes)
    T = vocab.aligned.to(P.dtype)
    P.block = "11_cost"
    out["11_cost"] = cost = b11_cost.forward(V, T)
    P.count(cost.numel() * (spec.EMB + 1))        # dots, plus |V|^2 once per voxel (approx.)
    P.block = "12_oca"
    out["12_oca"] = p = b12_oca.forward(P, cost, v3d, T)
    P.block = "13_merge"
    out["13_labels"] = b13_merge.forward(logits, cost, p, vocab)
    want = spec.shapes(len(vocab.names))
    for k, v in out.items():
        assert tuple(v.shape) == want[k], (k, tuple(v.shape), want[k])
    assert set(out) == set(want)
    return out, vocab
