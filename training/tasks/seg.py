"""The segmentation task: SegNet (8 humanoid labels), its loss, its validation and its parity check.

Data: the humanoid characters of the character cache (those `training.data.seglabels` labels). Input
(``--seg-input``): HKS of the cage at 16 times log-spaced in [0.01, 1] ("hks"), or the cage's positions
in the upright frame (z up, unit height, `cagenet_engine.network.upright_positions`) then HKS
("xyz_hks"), both from `cagenet_engine.network.segmentation_features` as at inference; with positions
each training step rotates them about +Z by a random angle and scales them by a random factor in
[1 - xyz_scale_jitter, 1 + xyz_scale_jitter], and with probability hks_dropout has its HKS flattened to
their means over the cage (`flatten_hks`), with probability xyz_dropout its positions (`flatten_positions`;
one draw decides both, so no step loses both; validation: none of these). Cage-offset augmentation: each
training mesh has cages at every `train_eps` offset (paper 0.005, 0.01, 0.015, 0.02) and one of them is
drawn per mesh per epoch; validation uses `test_eps` (0.005). Each training character gives its rest pose plus
`posed_variants` posed and wild-augmented copies.

Loss: cross-entropy on faces (`training.losses.segmentation_loss`): cage logits mapped to mesh vertices
with the rows of P, averaged over each face's three vertices. Meshes whose faces use more than
`max_rows` vertices keep a fixed random subset of faces, and each step uses `faces_per_step` of them.
The best epoch is the one of the lowest validation error (1 - face accuracy).
"""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path

import numpy as np
import torch

from cagenet_engine.network import segmentation_features, smooth_cage_logits
from cagenet_engine.specification import UPRIGHT_FEATURE_NAMES, default_architecture
from training import dataset
from training.config import SegConfig
from training.dataset import CageSampleDataset, mesh_logits, mesh_logits_numpy
from training.losses import faces_from_vertex_logits, segmentation_loss

BEST_KEY = "error"


def preprocess_options(config: SegConfig):
    """(training, validation) `training.preprocess.PreprocessOptions`: cages at every `train_eps`
    offset, validation at `test_eps`."""
    # without a cage there is no offset to augment: one sample per mesh variant
    train_eps = (config.test_eps,) if config.no_cage else config.train_eps
    return dataset.preprocess_options(
        config, train_eps=train_eps, validation_eps=(config.test_eps,),
        stylised_variants=config.stylised_variants, stylise_bulk=config.stylise_bulk,
        primitive_variants=config.primitive_variants,
    )


def training_groups(records: list[dict]) -> list[list[dict]]:
    """One group per mesh variant (character, variant): its samples at the cage offsets, in sorted order."""
    groups = defaultdict(list)
    for record in records:
        groups[(record["character"], record["variant"])].append(record)
    return [groups[key] for key in sorted(groups)]


def build_model(config: SegConfig):
    """A freshly initialised SegNet of trunk width `config.width` on input `config.seg_input`."""
    from training.model import SegNet

    return SegNet(seg_architecture(config.width, config.seg_input), k=config.k, seg_input=config.seg_input)


def seg_architecture(width: int, seg_input: str = "hks") -> dict:
    """SegNet's architecture dict for `seg_input`: the default one, or with trunk width (and MLP hidden
    sizes) `width`."""
    architecture = default_architecture("seg", seg_input=seg_input)
    if width:
        architecture["trunk"] = dict(architecture["trunk"], width=width, mlp_hidden=[width, width])
    return architecture


def _face_batch(face_rows: np.ndarray, chosen: np.ndarray):
    """Rows used by the faces `chosen` and those faces re-indexed into them: (rows (s,), faces (f,3))."""
    rows, inverse = np.unique(face_rows[chosen], return_inverse=True)
    return rows.astype(np.int64), inverse.reshape(-1, 3).astype(np.int64)


def sample_features(sample: dict, seg_input: str) -> torch.Tensor:
    """(c, C_in) float tensor: the net's input on one sample's cage, computed once and kept in the sample.

    "hks" is the HKS stored by the preprocessing; "xyz_hks" is `segmentation_features` of the sample's
    operators and cage vertices (unit-box frame: the upright frame does not depend on it).
    """
    tensors = sample["tensors"]
    if seg_input == "hks":
        return tensors["hks"]
    key = f"features_{seg_input}"
    if key not in tensors:
        features = segmentation_features(
            sample["cage_operators"], sample["arrays"]["cage_vertices"], seg_input=seg_input
        )
        tensors[key] = torch.as_tensor(features, dtype=tensors["hks"].dtype, device=tensors["hks"].device)
    return tensors[key]


# "xyz_aligned_hks" steps turn the aligned positions by at most this (radians) about +Z, so that the net
# does not rely on the principal axis more exactly than a character's pose gives it.
ALIGNED_TURN = np.radians(15.0)


def rotate_upright(
    features: torch.Tensor, angle: float, scale: float = 1.0, signs=(1.0, 1.0)
) -> torch.Tensor:
    """(c, C_in) "xyz_hks" / "xyz_aligned_hks" features with the positions (the first 3 columns) rotated by
    `angle` radians about +Z, their x and y then multiplied by `signs`, all three by `scale`; the other
    columns unchanged."""
    cosine, sine = float(np.cos(angle)) * scale, float(np.sin(angle)) * scale
    sx, sy = float(signs[0]), float(signs[1])
    rotation = features.new_tensor(
        [[sx * cosine, -sx * sine, 0.0], [sy * sine, sy * cosine, 0.0], [0.0, 0.0, scale]]
    )
    n = len(UPRIGHT_FEATURE_NAMES)
    return torch.cat([features[:, :n] @ rotation.T, features[:, n:]], dim=1)


def _flattened(features: torch.Tensor, columns: slice) -> torch.Tensor:
    """`features` with each of `columns` replaced by its mean over the cage (the rest unchanged)."""
    flat = features.clone()
    flat[:, columns] = features[:, columns].mean(dim=0, keepdim=True)
    return flat


def flatten_hks(features: torch.Tensor) -> torch.Tensor:
    """(c, C_in) "xyz_hks" / "xyz_aligned_hks" features with every HKS column (those after the positions)
    replaced by its mean over the cage: the positions unchanged, nothing left that tells one vertex from
    another but where it is."""
    return _flattened(features, slice(len(UPRIGHT_FEATURE_NAMES), None))


def flatten_positions(features: torch.Tensor) -> torch.Tensor:
    """(c, C_in) "xyz_hks" / "xyz_aligned_hks" features with the three position columns replaced by their
    means over the cage: the HKS unchanged, so that only the intrinsic shape tells vertices apart."""
    return _flattened(features, slice(0, len(UPRIGHT_FEATURE_NAMES)))


def step_loss_factory(config: SegConfig, device: torch.device):
    """The per-sample training step: forward on the cage, P rows of the drawn faces, face cross-entropy.

    With positions among the inputs, a random rotation about +Z and scale (`rotate_upright`) per step,
    and with probability `hks_dropout` the HKS flattened (`flatten_hks`), with probability `xyz_dropout`
    the positions (`flatten_positions`): one uniform draw per step picks at most one of the two.
    """
    per_step = int(config.faces_per_step)
    label_smoothing = float(config.label_smoothing)
    seg_input, jitter = config.seg_input, float(config.xyz_scale_jitter)
    hks_dropout, xyz_dropout = float(config.hks_dropout), float(config.xyz_dropout)

    def step_loss(model, sample, rng):
        arrays, tensors = sample["arrays"], sample["tensors"]
        n_faces = len(arrays["face_rows"])
        chosen = (
            np.arange(n_faces)
            if per_step <= 0 or n_faces <= per_step
            else np.sort(rng.choice(n_faces, size=per_step, replace=False))
        )
        rows, faces = _face_batch(arrays["face_rows"], chosen)
        features = sample_features(sample, seg_input)
        if seg_input != "hks":
            aligned = seg_input == "xyz_aligned_hks"  # canonical up to the signs of x and y: turn a little
            angle = rng.uniform(-ALIGNED_TURN, ALIGNED_TURN) if aligned else rng.uniform(0.0, 2.0 * np.pi)
            scale = rng.uniform(1.0 - jitter, 1.0 + jitter) if jitter else 1.0
            signs = rng.choice([-1.0, 1.0], size=2) if aligned else (1.0, 1.0)
            features = rotate_upright(features, angle, scale, signs=signs)
            # drawn only when asked, so that runs without it draw what they drew before
            if hks_dropout or xyz_dropout:
                draw = rng.random()
                if draw < hks_dropout:
                    features = flatten_hks(features)
                elif draw < hks_dropout + xyz_dropout:
                    features = flatten_positions(features)
        cage_logits = model(sample["operators"], features)
        return segmentation_loss(
            mesh_logits(sample, rows, cage_logits),
            torch.as_tensor(faces, device=device),
            tensors["face_labels"][torch.as_tensor(chosen, device=device)],
            label_smoothing=label_smoothing,
        )

    return step_loss


@torch.no_grad()
def ensemble_cage_logits(model, sample, rotation: float = 0.0) -> torch.Tensor:
    """(c, 8) cage logits of `model` on `sample` (eval mode), the character turned by `rotation` radians
    about +Z first (which changes the input of an "xyz_hks" net only). `model` may be a list of nets of
    one input: an ensemble, whose logits are the mean of theirs (as `cagenet_engine.network.SegNet` runs
    an ensemble checkpoint)."""
    models = list(model) if isinstance(model, (list, tuple)) else [model]
    if len({m.seg_input for m in models}) != 1:
        raise ValueError("the nets of an ensemble must take one seg input")
    seg_input = models[0].seg_input
    features = sample_features(sample, seg_input)
    if rotation and seg_input == "xyz_hks":  # the other inputs do not change when it turns
        features = rotate_upright(features, rotation)
    for net in models:
        net.eval()
    return sum(net(sample["operators"], features) for net in models) / len(models)


def face_logits(sample, cage_logits: torch.Tensor) -> torch.Tensor:
    """(m_s, 8) logits of each stored face of `sample`: `cage_logits` (c, 8) mapped to the mesh rows and
    averaged over each face's corners."""
    vertex_logits = mesh_logits(sample, np.arange(len(sample["arrays"]["rows"])), cage_logits)
    faces = torch.as_tensor(sample["arrays"]["face_rows"], device=cage_logits.device)
    return faces_from_vertex_logits(vertex_logits, faces)


@torch.no_grad()
def predict_faces(model, sample, rotation: float = 0.0, smoothing: float = 0.0) -> np.ndarray:
    """(m_s,) int64 predicted label of each stored face: `ensemble_cage_logits` (`model` one net or a
    list, `rotation`), smoothed by `smoothing` (`cagenet_engine.network.smooth_cage_logits`, as `segment`
    does; 0: raw, as the training runs select their best epoch), then `face_logits`."""
    logits = ensemble_cage_logits(model, sample, rotation)
    if smoothing:
        smoothed = smooth_cage_logits(sample["cage_operators"], logits.double().cpu().numpy(), smoothing)
        logits = torch.as_tensor(smoothed, dtype=logits.dtype, device=logits.device)
    return face_logits(sample, logits).argmax(dim=1).cpu().numpy()


def validation_metrics(
    model, val_set: CageSampleDataset, rotation: float = 0.0, smoothing: float = 0.0
) -> dict:
    """Face accuracy per validation mesh (eps 0.005 cages), averaged over meshes; error = 1 - accuracy.

    ``per_character`` maps each validation mesh's character to its accuracy (kept in the checkpoint
    metadata, not in log.csv). `rotation`: turn every character by this many radians about +Z first
    (`predict_faces`); `smoothing`: the cage logits' smoothing time (`predict_faces`).
    """
    per_character = {}
    for index in range(len(val_set)):
        sample = val_set[index]
        predicted = predict_faces(model, sample, rotation, smoothing)
        per_character[sample["record"]["character"]] = float(
            np.mean(predicted == sample["arrays"]["face_labels"])
        )
    accuracies = list(per_character.values())
    accuracy = float(np.mean(accuracies))
    return {
        "accuracy": accuracy,
        "error": 1.0 - accuracy,
        "min_accuracy": float(np.min(accuracies)),
        "per_character": per_character,
    }


def parity(model, checkpoint_path: Path, val_set: CageSampleDataset) -> dict:
    """Max |torch - numpy| of the cage logits on the first validation mesh, and label agreement."""
    from cagenet_engine.network import SegNet as NumpySegNet

    sample = val_set[0]
    model.eval()
    with torch.no_grad():
        features = sample_features(sample, model.seg_input)
        torch_logits = model(sample["operators"], features).double().cpu().numpy()
    numpy_net = NumpySegNet.from_checkpoint(checkpoint_path)
    numpy_logits = numpy_net(
        sample["cage_operators"],
        numpy_net.features(sample["cage_operators"], sample["arrays"]["cage_vertices"]),
    )
    faces = sample["arrays"]["face_rows"]
    torch_faces = mesh_logits_numpy(sample, torch_logits)[faces].mean(axis=1).argmax(axis=1)
    numpy_faces = mesh_logits_numpy(sample, numpy_logits)[faces].mean(axis=1).argmax(axis=1)
    return {
        "character": sample["record"]["character"],
        "max_abs_logit_difference": float(np.abs(torch_logits - numpy_logits).max()),
        "face_label_agreement": float(np.mean(torch_faces == numpy_faces)),
    }
