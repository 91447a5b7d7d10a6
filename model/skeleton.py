"""Skeleton descriptions: the single source of truth for joint counts, mirroring and feet.

Numpy-free and torch-free; a bundle's manifest carries ``Skeleton.to_dict()`` and the service
rebuilds it with ``Skeleton.from_dict``.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Skeleton:
    name: str
    joints: tuple[str, ...]  # joint names, in pose order (pose = 3 * len(joints) numbers)
    parents: tuple[int, ...]  # parent index per joint, -1 for the root (index 0)
    pairs: tuple[tuple[int, int], ...]  # (left, right) joint pairs swapped by mirroring
    heels: tuple[int, ...]  # (left, right) heel joints: footstep analysis and the floor
    toes: tuple[int, ...]  # toe joints (may repeat the heels where the character has none)
    hips: tuple[int, int]  # (left, right) hip joints: the across vector for facing
    shoulders: tuple[int, int]  # (left, right) shoulder joints: the across vector for facing
    unit_cm: float = 100.0  # centimetres per position unit (positions are metres: 100)

    def __post_init__(self) -> None:
        n = len(self.joints)
        if len(self.parents) != n:
            raise ValueError(f"skeleton {self.name}: {n} joints but {len(self.parents)} parents")
        if self.parents[0] != -1 or any(not (0 <= p < i) for i, p in enumerate(self.parents) if i):
            raise ValueError(f"skeleton {self.name}: parents must be -1 for joint 0, then an earlier joint")
        used = [j for pair in self.pairs for j in pair] + list(self.heels) + list(self.toes)
        used += list(self.hips) + list(self.shoulders)
        if any(not 0 <= j < n for j in used):
            raise ValueError(f"skeleton {self.name}: a joint index is out of range [0, {n})")

    @property
    def num_joints(self) -> int:
        return len(self.joints)

    @property
    def pose_dim(self) -> int:
        return 3 * len(self.joints)

    def mirror_permutation(self) -> list[int]:
        """Joint index map that swaps every left/right pair (an involution)."""
        perm = list(range(self.num_joints))
        for left, right in self.pairs:
            perm[left], perm[right] = right, left
        return perm

    def bones(self) -> list[tuple[int, int]]:
        """(parent, child) for every non-root joint."""
        return [(p, j) for j, p in enumerate(self.parents) if p >= 0]

    def to_dict(self) -> dict:
        return {
            "name": self.name,
            "joints": list(self.joints),
            "parents": list(self.parents),
            "pairs": [list(p) for p in self.pairs],
            "heels": list(self.heels),
            "toes": list(self.toes),
            "hips": list(self.hips),
            "shoulders": list(self.shoulders),
            "unit_cm": self.unit_cm,
        }

    @classmethod
    def from_dict(cls, d: dict) -> "Skeleton":
        return cls(
            name=d["name"],
            joints=tuple(d["joints"]),
            parents=tuple(int(p) for p in d["parents"]),
            pairs=tuple((int(a), int(b)) for a, b in d["pairs"]),
            heels=tuple(int(j) for j in d["heels"]),
            toes=tuple(int(j) for j in d["toes"]),
            hips=(int(d["hips"][0]), int(d["hips"][1])),
            shoulders=(int(d["shoulders"][0]), int(d["shoulders"][1])),
            unit_cm=float(d.get("unit_cm", 100.0)),
        )


# The 21-joint MoGlow locomotion skeleton (joints from the CMU BVH hierarchy).
CMU21 = Skeleton(
    name="cmu21",
    joints=(
        "Hips",
        "LeftUpLeg", "LeftLeg", "LeftFoot", "LeftToeBase",
        "RightUpLeg", "RightLeg", "RightFoot", "RightToeBase",
        "Spine", "Spine1", "Neck1", "Head",
        "LeftArm", "LeftForeArm", "LeftHand", "LeftHandIndex1",
        "RightArm", "RightForeArm", "RightHand", "RightHandIndex1",
    ),
    parents=(-1, 0, 1, 2, 3, 0, 5, 6, 7, 0, 9, 10, 11, 11, 13, 14, 15, 11, 17, 18, 19),
    pairs=((1, 5), (2, 6), (3, 7), (4, 8), (13, 17), (14, 18), (15, 19), (16, 20)),
    heels=(3, 7),
    toes=(4, 8),
    hips=(1, 5),
    shoulders=(13, 17),
)

# The 15-joint DeepMimic humanoid3d character (order of its character file); ankles are heels.
HUMANOID3D = Skeleton(
    name="humanoid3d",
    joints=(
        "root", "chest", "neck",
        "right_hip", "right_knee", "right_ankle", "right_shoulder", "right_elbow", "right_wrist",
        "left_hip", "left_knee", "left_ankle", "left_shoulder", "left_elbow", "left_wrist",
    ),
    parents=(-1, 0, 1, 0, 3, 4, 1, 6, 7, 0, 9, 10, 1, 12, 13),
    pairs=((9, 3), (10, 4), (11, 5), (12, 6), (13, 7), (14, 8)),
    heels=(11, 5),
    toes=(11, 5),
    hips=(9, 3),
    shoulders=(12, 6),
)

SKELETONS = {s.name: s for s in (CMU21, HUMANOID3D)}


def get_skeleton(name: str) -> Skeleton:
    try:
        return SKELETONS[name]
    except KeyError:
        raise ValueError(f"unknown skeleton {name!r} (expected one of {sorted(SKELETONS)})") from None
