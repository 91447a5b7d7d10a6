"""The data pipeline (numpy only): mocap files -> the MoGlow representation -> 4 s clips at 20 fps.

Modules (nothing is imported here, so `import model.data.X` loads only what it needs):
- `bvh` (`read_bvh`), `deepmimic` (`read_deepmimic`), `moglow` (`read_moglow`), `readers`
  (`read_take`, by file type): the readers; BVH and DeepMimic give a `motion.Take` of world
  joint positions at 20 fps (rotations slerp-resampled before forward kinematics).
- `representation`: `to_representation` (poses + controls, docs/CONTRACTS.md "Units and
  frames"); integrating controls and placing poses in the world is `model.runtime.trajectory`.
- `clips`: `slice_clips`, `mirror_clips`, `reverse_clips`, `augment`, `split`, `split_segments`.
- `dataset`: `PreparedData`, `load_prepared`, `save_prepared`.
- `prepare`: the `modiff prepare` command.
The normalization statistics are `model.runtime.normalization.Normalization` (one class for
training and serving).
"""
