"""``"format": "bvh"``: a finished generation or reconstruction as a BVH take (both transports).

Engine side: the conversion is ``model.runtime.bvh_writer`` on the manifest's skeleton, and
transports reach it through their model's handle (``ServedModel.generation_bvh`` and siblings),
running it in a worker thread on the frames the engine returned (no model call). A generation's
take is the history frames the model used, then the generated frames, on one world path; its
bone offsets are measured on the history (the recorded frames). A reconstruction's take is the
clip as returned, placed along its controls from the origin, with offsets measured on the
observed joints. ``POST /bvh`` converts a take the client holds (the demo page's stream), frames
and root states as the service sent them.
"""

from __future__ import annotations

import numpy as np

from model.runtime.bundle import Manifest
from model.runtime.bvh_writer import poses_to_bvh
from model.runtime.trajectory import frame_states, history_trajectory


def generation_bvh(manifest: Manifest, history_poses: np.ndarray, history_controls: np.ndarray,
                   frames: np.ndarray, trajectory: np.ndarray) -> str:
    """BVH text of the history (T_h, P) followed by the generated frames (N, P) on their trajectory (N, 3)."""
    poses = np.concatenate([history_poses, frames])
    path = np.concatenate([history_trajectory(history_controls), trajectory])
    observed = np.zeros((len(poses), manifest.skeleton.num_joints), bool)
    observed[: len(history_poses)] = True
    return poses_to_bvh(manifest.skeleton, manifest.fps, poses, path, observed)


def reconstruction_bvh(manifest: Manifest, poses: np.ndarray, controls: np.ndarray, filled: np.ndarray) -> str:
    """BVH text of a reconstructed clip (F, P), placed along its controls (F, 3), frame 0 at the origin."""
    return poses_to_bvh(manifest.skeleton, manifest.fps, poses, frame_states(controls), ~np.asarray(filled, bool))


def take_bvh(manifest: Manifest, frames: np.ndarray, trajectory: np.ndarray) -> str:
    """BVH text of frames (N, P) the service sent, on their root states (N, 3); offsets from all of them."""
    return poses_to_bvh(manifest.skeleton, manifest.fps, frames, trajectory)
