"""Write ``examples/generate_request.json`` from a real recorded clip of ``data/prepared/humanoid3d.npz``.

The clip is a natural walk with gentle turns (DeepMimic ``humanoid3d_long_walk1``, MIT licence; see
``data/mocap/PROVENANCE.md``). Its first 20 frames are the history (the service uses the last
``history_frames`` of them) and the controls of the next 40 frames steer the generation, so the
request asks for 40 frames. Run from the repository root:

    .venv/bin/python examples/make_generate_request.py [--data data/prepared/humanoid3d.npz] [--clip 6]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

HISTORY, FRAMES = 20, 40


def build(data: Path, clip: int) -> dict:
    """The request body for clip ``clip`` of a prepared file."""
    z = np.load(data, allow_pickle=False)
    c = z["clips"][clip].astype(np.float64)  # (80, 3J + 3): poses then [dx, dz, dr]
    poses, controls = c[:, :-3], c[:, -3:]
    return {
        "session_id": f"{Path(str(z['source'][clip])).stem}.clip{clip}",
        "history": {"poses": np.round(poses[:HISTORY], 5).tolist(),
                    "controls": np.round(controls[:HISTORY], 5).tolist()},
        "controls": np.round(controls[HISTORY:HISTORY + FRAMES], 5).tolist(),
        "seed": 42,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=Path("data/prepared/humanoid3d.npz"))
    parser.add_argument("--clip", type=int, default=6)
    parser.add_argument("--out", type=Path, default=Path(__file__).with_name("generate_request.json"))
    args = parser.parse_args()
    args.out.write_text(json.dumps(build(args.data, args.clip), separators=(",", ":")) + "\n")


if __name__ == "__main__":
    main()
