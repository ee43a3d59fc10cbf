"""Training losses of the two networks (DESIGN.md, method 4-5).

Skinning: ``KL(s || s_hat) + 0.1 * L_p(s_hat)`` on mesh vertices, with a symmetry-dependent exponent
``p = 0.3 + 0.05 * Sym(s_hat, s)``. Segmentation: cross-entropy on faces after mapping cage logits to
the mesh with P and averaging each face's three vertex logits.

The paper's supplement defines Sym with the constants delta_s = 30 and eps_s = 1e-5; the supplement is
not available to us, so this module implements the following reading, documented in docs/TRAINING.md:

* symmetric vertices are pairs (i, j) whose positions mirror each other across the yz plane
  (found in preprocessing, `training.preprocess`), with bones mapped to their mirrored bones;
* the asymmetry of a weight row pair is half the L1 distance ``0.5 * |w_i - w_j[mirror bones]|_1`` (in
  [0, 1]); ``Sym = mean over pairs of 1 - exp(-delta_s * max(asym(s_hat) - asym(s), 0))``: 0 when the
  prediction is as symmetric as the artist's weights, towards 1 as it gets more lopsided;
* ``L_p(s_hat) = mean over vertices of sum_b (s_hat_ib + eps_s)^p``, with p < 1 favouring few
  influences; eps_s keeps the gradient finite at 0. p is treated as a constant in each step (no
  gradient flows through Sym).
"""

from __future__ import annotations

import torch
import torch.nn.functional as functional

LP_WEIGHT = 0.1
LP_BASE_EXPONENT = 0.3
LP_SYMMETRY_GAIN = 0.05
SYMMETRY_SHARPNESS = 30.0  # delta_s
SPARSITY_EPS = 1e-5  # eps_s


def symmetry_score(
    predicted: torch.Tensor, target: torch.Tensor, mirror_rows: torch.Tensor, bone_mirror: torch.Tensor
) -> torch.Tensor:
    """Sym(s_hat, s) in [0, 1]: how much less symmetric the prediction is than the ground truth.

    Parameters
    ----------
    predicted, target : (r, B) float tensors
        Predicted and ground-truth weight rows (rows sum to 1).
    mirror_rows : (r,) int64 tensor
        For each row the row of its mirrored vertex, or -1 where the vertex has no mirror partner.
    bone_mirror : (B,) int64 tensor
        Bone b's mirrored bone (itself for bones on the symmetry plane).

    Returns
    -------
    () float tensor, 0 when no row has a partner.
    """
    has_partner = mirror_rows >= 0
    if not bool(has_partner.any()):
        return predicted.new_zeros(())
    rows = torch.nonzero(has_partner).squeeze(1)
    partners = mirror_rows[rows]
    asym_pred = 0.5 * (predicted[rows] - predicted[partners][:, bone_mirror]).abs().sum(dim=1)
    asym_true = 0.5 * (target[rows] - target[partners][:, bone_mirror]).abs().sum(dim=1)
    excess = torch.clamp(asym_pred - asym_true, min=0.0)
    return (1.0 - torch.exp(-SYMMETRY_SHARPNESS * excess)).mean()


def skinning_loss(
    mesh_logits: torch.Tensor,
    target: torch.Tensor,
    mirror_rows: torch.Tensor | None = None,
    bone_mirror: torch.Tensor | None = None,
    lp_weight: float = LP_WEIGHT,
) -> dict[str, torch.Tensor]:
    """KL + 0.1 * L_p on a set of mesh vertices.

    Parameters
    ----------
    mesh_logits : (r, B) float tensor
        Logits on r mesh vertices (cage logits mapped with the rows of P); softmax over bones.
    target : (r, B) float tensor
        Ground-truth weights, rows >= 0 summing to 1.
    mirror_rows : (r,) int64 tensor or None
        Mirror partner rows (-1: none); None disables the symmetry term (p = 0.3).
    bone_mirror : (B,) int64 tensor or None
        Mirrored bone of each bone; needed with `mirror_rows`.
    lp_weight : float
        Weight of the sparsity term (the paper's 0.1; 0 trains on KL alone).

    Returns
    -------
    dict with "loss" (differentiable), and detached "kl", "lp", "p", "sym" for logging.
    """
    if mesh_logits.shape != target.shape or mesh_logits.ndim != 2:
        raise ValueError(
            "mesh_logits and target must both be (r, B); "
            f"got {tuple(mesh_logits.shape)} and {tuple(target.shape)}"
        )
    # Rounding leaves some artist rows with entries like -1.7e-19 (one anny MakeHuman body): xlogy of a
    # negative is NaN, which made the logged loss NaN while the gradient stayed finite.
    target = target.clamp(min=0.0)
    log_pred = functional.log_softmax(mesh_logits, dim=1)
    kl = (torch.xlogy(target, target) - target * log_pred).sum(dim=1).mean()
    predicted = log_pred.exp()
    if mirror_rows is not None:
        if bone_mirror is None:
            raise ValueError("bone_mirror (B,) is required together with mirror_rows")
        sym = symmetry_score(predicted.detach(), target, mirror_rows, bone_mirror)
    else:
        sym = predicted.new_zeros(())
    p = LP_BASE_EXPONENT + LP_SYMMETRY_GAIN * sym
    lp = (predicted + SPARSITY_EPS).pow(p).sum(dim=1).mean()
    loss = kl + lp_weight * lp
    return {"loss": loss, "kl": kl.detach(), "lp": lp.detach(), "p": p.detach(), "sym": sym.detach()}


def faces_from_vertex_logits(vertex_logits: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """(m, L) face logits: the mean of each face's three vertex logits.

    Parameters
    ----------
    vertex_logits : (r, L) float tensor
    faces : (m, 3) int64 tensor of row indices into `vertex_logits`.
    """
    return vertex_logits[faces].mean(dim=1)


def segmentation_loss(
    vertex_logits: torch.Tensor, faces: torch.Tensor, face_labels: torch.Tensor, label_smoothing: float = 0.0
) -> dict:
    """Cross-entropy on faces after averaging vertex logits to faces.

    Parameters
    ----------
    vertex_logits : (r, L) float tensor
        Cage logits mapped to r mesh vertices with P.
    faces : (m, 3) int64 tensor
        Faces as row indices into `vertex_logits`.
    face_labels : (m,) int64 tensor
        Label of each face in [0, L).
    label_smoothing : float
        In [0, 1): the target puts ``1 - label_smoothing`` on the face's label and spreads
        ``label_smoothing`` evenly over all L labels (torch's cross_entropy); 0 is plain cross-entropy.

    Returns
    -------
    dict with "loss" (differentiable) and detached "accuracy" (fraction of faces right).
    """
    if faces.ndim != 2 or faces.shape[1] != 3 or face_labels.shape != faces.shape[:1]:
        raise ValueError(
            "faces must be (m, 3) and face_labels (m,); "
            f"got {tuple(faces.shape)} and {tuple(face_labels.shape)}"
        )
    if not 0.0 <= label_smoothing < 1.0:
        raise ValueError(f"label_smoothing must lie in [0, 1) (0: off), got {label_smoothing}")
    face_logits = faces_from_vertex_logits(vertex_logits, faces)
    loss = functional.cross_entropy(face_logits, face_labels, label_smoothing=label_smoothing)
    accuracy = (face_logits.argmax(dim=1) == face_labels).float().mean()
    return {"loss": loss, "accuracy": accuracy.detach()}
