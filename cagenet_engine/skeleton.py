"""The armature the engine skins to: bones as segments (head -> tail) in a parent hierarchy.

`Skeleton` is validated once at construction, so every later stage can trust it: at least one bone,
unique non-empty names, finite (B,3) heads and tails, no bone of zero length, parents in [-1, B) with no
cycle. Geometry helpers (closest points on the bone segments, distances) are vectorised over points and
bones.
"""

from collections.abc import Sequence

import numpy as np

# A bone is "of zero length" when its length is at most this fraction of the skeleton's extent (the
# diagonal of the box around all heads and tails; an extent below 1 counts as 1). Relative, so rigs in
# millimetres and in metres are judged alike, and float noise on a coincident head and tail is caught.
ZERO_LENGTH_RELATIVE = 1e-9


class Skeleton:
    """B bones, each a segment from `heads[b]` to `tails[b]`, with a parent index (-1 = root).

    Parameters
    ----------
    names : sequence of B str
        Unique, non-empty bone names (Blender's bone names; vertex groups are named after them).
    heads : (B,3) array-like of finite real numbers
        Bone head positions, in the same frame as the mesh vertices.
    tails : (B,3) array-like of finite real numbers
        Bone tail positions.
    parents : (B,) array-like of int
        Index of each bone's parent bone, or -1 for a root. Several roots are allowed.

    Attributes
    ----------
    names : tuple of B str
    heads, tails : (B,3) float64, read-only
    parents : (B,) int64, read-only
    n_bones : int
        B.

    Raises
    ------
    ValueError
        No bones; names that are empty, duplicated or not strings; heads/tails of the wrong shape or
        holding NaN/inf; a bone of zero length (named in the message); a parent index out of range, a
        bone that is its own parent, or a cycle in the hierarchy (the bones on it are named).
    """

    def __init__(self, names: Sequence[str], heads, tails, parents):
        names = _check_names(names)
        n_bones = len(names)
        heads = _check_points(heads, n_bones, "heads")
        tails = _check_points(tails, n_bones, "tails")
        parents = _check_parents(parents, names)
        _refuse_zero_length(names, heads, tails)
        for array in (heads, tails, parents):
            array.setflags(write=False)
        self.names = names
        self.heads = heads
        self.tails = tails
        self.parents = parents

    @property
    def n_bones(self) -> int:
        return len(self.names)

    def __len__(self) -> int:
        return self.n_bones

    def __repr__(self) -> str:
        shown = ", ".join(self.names[:4]) + (", ..." if self.n_bones > 4 else "")
        return f"Skeleton({self.n_bones} bones: {shown})"

    @property
    def lengths(self) -> np.ndarray:
        """(B,) float64: length of every bone segment (all > 0)."""
        return np.linalg.norm(self.tails - self.heads, axis=1)

    def depths(self) -> np.ndarray:
        """(B,) int64: number of ancestors of every bone (0 for a root)."""
        return _depths(self.parents)

    def children(self, bone: int) -> np.ndarray:
        """(k,) int64: indices of the bones whose parent is `bone`."""
        return np.flatnonzero(self.parents == bone).astype(np.int64)

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """((3,), (3,)) float64: the lowest and highest corner of the box around all heads and tails."""
        points = np.concatenate([self.heads, self.tails])
        return points.min(axis=0), points.max(axis=0)

    def closest_points(self, points) -> tuple[np.ndarray, np.ndarray]:
        """Closest point on every bone segment to every point.

        Parameters
        ----------
        points : (n,3) array-like of float

        Returns
        -------
        closest : (n,B,3) float64
            closest[i, b] is the point of segment b nearest to points[i].
        t : (n,B) float64 in [0, 1]
            The segment parameter of that point: closest = heads + t * (tails - heads).
        """
        P = _as_points(points)
        t = self._segment_parameters(P)
        closest = self.heads[None] + t[..., None] * (self.tails - self.heads)[None]
        return closest, t

    def distances(self, points) -> np.ndarray:
        """(n,B) float64: Euclidean distance from every point to every bone segment."""
        P = _as_points(points)
        t = self._segment_parameters(P)
        axis = self.tails - self.heads
        # |p - h - t a|^2 expanded, so no (n,B,3) array is needed.
        relative_sq = (
            np.einsum("ij,ij->i", P, P)[:, None]
            - 2.0 * P @ self.heads.T
            + np.einsum("ij,ij->i", self.heads, self.heads)[None]
        )
        along = P @ axis.T - np.einsum("ij,ij->i", self.heads, axis)[None]
        squared = relative_sq - 2.0 * t * along + t * t * np.einsum("ij,ij->i", axis, axis)[None]
        return np.sqrt(np.maximum(squared, 0.0))

    def _segment_parameters(self, P: np.ndarray) -> np.ndarray:
        axis = self.tails - self.heads
        length_sq = np.einsum("ij,ij->i", axis, axis)
        along = P @ axis.T - np.einsum("ij,ij->i", self.heads, axis)[None]
        return np.clip(along / length_sq[None], 0.0, 1.0)

    def transformed(self, transform) -> "Skeleton":
        """The same skeleton with heads and tails mapped by `transform.apply` (e.g. a UnitBoxTransform)."""
        return Skeleton(self.names, transform.apply(self.heads), transform.apply(self.tails), self.parents)

    def to_dict(self) -> dict:
        """JSON-serialisable description (names, heads, tails, parents as lists)."""
        return {
            "names": list(self.names),
            "heads": self.heads.tolist(),
            "tails": self.tails.tolist(),
            "parents": self.parents.tolist(),
        }

    @classmethod
    def from_dict(cls, data: dict) -> "Skeleton":
        """Inverse of `to_dict`; validated like the constructor."""
        missing = [key for key in ("names", "heads", "tails", "parents") if key not in data]
        if missing:
            raise ValueError(
                f"Skeleton.from_dict: missing keys {missing}; expected names, heads, tails, parents"
            )
        return cls(data["names"], data["heads"], data["tails"], data["parents"])


# A bone with one child "ends at it" when its tail lies within this share of the head-to-child-head
# distance of the child's head. An armature whose bones with one child mostly do not (fewer than
# TAILS_ON_CHAINS of them) has tails that are not its chains: glTF stores no tails, and Blender's importer
# makes some up (the Khronos Fox's point across its chains, the Godot robot's run 3 to 4 times past their
# child). Among the 30 test and validation characters Blender imported, the three with made-up tails end
# 0% of such bones at their child, every other 83% to 100%.
CHAIN_GAP = 0.1
TAILS_ON_CHAINS = 0.5


def chain_tails(heads, tails, parents, *, min_length=1e-6) -> tuple[np.ndarray, np.ndarray]:
    """Bone tails by the child rule: (tails (B,3) float64, derived (B,) bool).

    heads, tails : (B,3) float; parents : (B,) int, -1 for a root.
    One child: its head. Several: the head plus the mean offset of their heads. A leaf: its head plus its
    parent's (new) bone vector. Roots without children, and bones the rule would make shorter than
    `min_length` times the skeleton's size, keep the given tail (`derived` False).
    """
    heads = np.asarray(heads, dtype=np.float64)
    given = np.asarray(tails, dtype=np.float64)
    parents = np.asarray(parents, dtype=np.int64)
    n_bones = len(heads)
    children = [[] for _ in range(n_bones)]
    for bone, parent in enumerate(parents):
        if parent >= 0:
            children[parent].append(bone)
    size = float(np.ptp(np.vstack([heads, given]), axis=0).max()) or 1.0
    out = given.copy()
    derived = np.zeros(n_bones, dtype=bool)
    for bone in range(n_bones):
        if children[bone]:
            offset = (heads[children[bone]] - heads[bone]).mean(axis=0)
            if np.linalg.norm(offset) > min_length * size:
                out[bone] = heads[bone] + offset
                derived[bone] = True
    for bone in np.argsort(_depths(parents), kind="stable"):  # every parent before its children
        parent = parents[bone]
        if not children[bone] and parent >= 0:
            vector = out[parent] - heads[parent]
            if np.linalg.norm(vector) > min_length * size:
                out[bone] = heads[bone] + vector
                derived[bone] = True
    return out, derived


def _depths(parents) -> np.ndarray:
    """(B,) int64: number of ancestors of every bone of an acyclic `parents` (0 for a root)."""
    parents = np.asarray(parents, dtype=np.int64)
    depth = np.full(len(parents), -1, dtype=np.int64)
    for bone in range(len(parents)):
        chain = []
        current = bone
        while current != -1 and depth[current] < 0:
            if len(chain) > len(parents):
                raise ValueError(f"parents: bone {bone} lies on or above a cycle")
            chain.append(current)
            current = int(parents[current])
        base = -1 if current == -1 else int(depth[current])
        for offset, member in enumerate(reversed(chain), start=1):
            depth[member] = base + offset
    return depth


def tails_follow_chains(skeleton: "Skeleton") -> bool:
    """Whether at least TAILS_ON_CHAINS of the bones with exactly one child end at that child's head
    (within CHAIN_GAP of the distance between the two heads); True when no bone has exactly one child."""
    counts = np.bincount(skeleton.parents[skeleton.parents >= 0], minlength=skeleton.n_bones)
    single = np.flatnonzero(counts == 1)
    if not single.size:
        return True
    child = np.array([skeleton.children(b)[0] for b in single])
    reach = np.linalg.norm(skeleton.heads[child] - skeleton.heads[single], axis=1)
    gap = np.linalg.norm(skeleton.tails[single] - skeleton.heads[child], axis=1)
    return bool(np.mean(gap <= CHAIN_GAP * reach) >= TAILS_ON_CHAINS)


def repair_tails(skeleton: "Skeleton") -> tuple["Skeleton", bool]:
    """(skeleton, repaired): the skeleton as given when its tails follow its chains (`tails_follow_chains`),
    else the same bones with every tail by the child rule (`chain_tails`) and True.

    Bone heat measures distances to the bone segments, so made-up tails move every weight: on the test Fox
    (glTF) bone heat is at L1 1.06 from the artists' weights with the tails Blender's importer gave it, and
    0.55 with these (benchmarks/bone_tails.py).
    """
    if not isinstance(skeleton, Skeleton):
        raise ValueError(f"skeleton must be a cagenet_engine.Skeleton, got {type(skeleton).__name__}")
    if tails_follow_chains(skeleton):
        return skeleton, False
    tails, _ = chain_tails(skeleton.heads, skeleton.tails, skeleton.parents)
    return Skeleton(list(skeleton.names), skeleton.heads, tails, skeleton.parents), True


def _as_points(points) -> np.ndarray:
    P = np.asarray(points, dtype=np.float64)
    if P.ndim != 2 or P.shape[1] != 3:
        raise ValueError(f"points must have shape (n, 3), got shape {P.shape}")
    return P


def _check_names(names) -> tuple[str, ...]:
    if isinstance(names, str):
        raise ValueError("Skeleton names must be a sequence of bone names, got a single string")
    try:
        names = tuple(names)
    except TypeError:
        raise ValueError(
            f"Skeleton names must be a sequence of str, got {type(names).__name__}"
        ) from None
    if len(names) == 0:
        raise ValueError(
            "Skeleton has no bones; pass at least one bone (an armature with no bones cannot be skinned)"
        )
    for index, name in enumerate(names):
        if not isinstance(name, str) or not name:
            raise ValueError(
                f"Skeleton bone {index} has name {name!r}; every bone needs a non-empty str name"
            )
    seen: dict[str, int] = {}
    for index, name in enumerate(names):
        if name in seen:
            raise ValueError(
                f"Skeleton bone name {name!r} is used by bones {seen[name]} and {index}; names must be "
                "unique (they become vertex group names)"
            )
        seen[name] = index
    return names


def _check_points(points, n_bones: int, argument: str) -> np.ndarray:
    try:
        array = np.array(points, dtype=np.float64)
    except (ValueError, TypeError) as error:
        raise ValueError(
            f"Skeleton {argument} must be a numeric array of shape ({n_bones}, 3): {error}"
        ) from None
    if array.shape != (n_bones, 3):
        raise ValueError(
            f"Skeleton {argument} must have shape (B, 3) = ({n_bones}, 3) for {n_bones} bone names, "
            f"got shape {array.shape}"
        )
    finite = np.isfinite(array).all(axis=1)
    if not finite.all():
        bone = int(np.flatnonzero(~finite)[0])
        raise ValueError(
            f"Skeleton {argument} hold NaN or infinite coordinates for {int((~finite).sum())} bones "
            f"(first: bone {bone}); fix the armature's bone positions"
        )
    return array


def _check_parents(parents, names: tuple[str, ...]) -> np.ndarray:
    n_bones = len(names)
    raw = np.asarray(parents)
    if raw.shape != (n_bones,):
        raise ValueError(f"Skeleton parents must have shape (B,) = ({n_bones},), got shape {raw.shape}")
    integral = np.issubdtype(raw.dtype, np.integer) or (
        np.issubdtype(raw.dtype, np.floating) and bool(np.all(np.isfinite(raw) & (raw == np.round(raw))))
    )
    if raw.dtype == np.bool_ or not integral:
        raise ValueError(
            f"Skeleton parents must be integer bone indices (-1 for a root), got {raw.tolist()[:8]}"
        )
    array = raw.astype(np.int64)
    out_of_range = (array < -1) | (array >= n_bones)
    if out_of_range.any():
        bone = int(np.flatnonzero(out_of_range)[0])
        raise ValueError(
            f"Skeleton bone {names[bone]!r} has parent index {int(array[bone])}, outside [-1, {n_bones - 1}] "
            "(-1 marks a root)"
        )
    own = array == np.arange(n_bones)
    if own.any():
        bone = int(np.flatnonzero(own)[0])
        raise ValueError(f"Skeleton bone {names[bone]!r} is its own parent; use -1 for a root bone")
    # Walking up from every bone reaches a root unless the bone lies on or above a cycle.
    state = np.zeros(n_bones, dtype=np.int8)  # 0 unvisited, 1 on the current walk, 2 reaches a root
    for start in range(n_bones):
        walk = []
        current = start
        while current != -1 and state[current] == 0:
            state[current] = 1
            walk.append(current)
            current = int(array[current])
        if current != -1 and state[current] == 1:
            cycle = walk[walk.index(current):]
            raise ValueError(
                "Skeleton parents contain a cycle through bones "
                + " -> ".join(repr(names[b]) for b in cycle + [current])
                + "; every chain of parents must end at a root (-1)"
            )
        state[walk] = 2
    return array


def _refuse_zero_length(names: tuple[str, ...], heads: np.ndarray, tails: np.ndarray) -> None:
    points = np.concatenate([heads, tails])
    extent = float(np.linalg.norm(points.max(axis=0) - points.min(axis=0)))
    threshold = ZERO_LENGTH_RELATIVE * max(extent, 1.0)
    lengths = np.linalg.norm(tails - heads, axis=1)
    short = lengths <= threshold
    if short.any():
        listed = ", ".join(repr(names[b]) for b in np.flatnonzero(short)[:5])
        raise ValueError(
            f"Skeleton has {int(short.sum())} bone(s) of zero length ({listed}): head and tail coincide, so "
            "the bone has no direction; move the tail away from the head or remove the bone"
        )
