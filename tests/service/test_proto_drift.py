"""The committed stubs in modiff/v1/ are exactly what grpcio-tools makes of proto/modiff/v1/modiff.proto."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
PROTO = "modiff/v1/modiff.proto"
STUBS = ("modiff_pb2.py", "modiff_pb2_grpc.py", "modiff_pb2.pyi")
REGENERATE = ("python -m grpc_tools.protoc -Iproto --python_out=. --grpc_python_out=. --pyi_out=. "
              "proto/modiff/v1/modiff.proto")

# Lines that only record which protoc / grpcio-tools wrote the file.
_VERSION_LINES = [
    re.compile(r"^# Protobuf Python Version: .*$", re.M),
    re.compile(r"^GRPC_GENERATED_VERSION = .*$", re.M),
    re.compile(r"^_runtime_version\.ValidateProtobufRuntimeVersion\(\n(?:.*\n)*?\)$", re.M),
]


def _normalized(text: str) -> str:
    for pattern in _VERSION_LINES:
        text = pattern.sub("<version>", text)
    return text


def _generate(out: Path) -> Path:
    pytest.importorskip("grpc_tools")
    cmd = [sys.executable, "-m", "grpc_tools.protoc", "-Iproto", f"--python_out={out}",
           f"--grpc_python_out={out}", f"--pyi_out={out}", f"proto/{PROTO}"]
    done = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    return out / "modiff" / "v1"


def test_stubs_match_the_proto(tmp_path):
    fresh = _generate(tmp_path)
    for name in STUBS:
        committed = (REPO / "modiff" / "v1" / name).read_text()
        regenerated = (fresh / name).read_text()
        assert _normalized(committed) == _normalized(regenerated), (
            f"modiff/v1/{name} has drifted from proto/{PROTO}; regenerate from the repository root with: {REGENERATE}")


def test_descriptor_matches_the_proto(tmp_path):
    """Independent of the generator's version: the schema compiled into the stub is the proto's."""
    pytest.importorskip("grpc_tools")
    from google.protobuf import descriptor_pb2

    from modiff.v1 import modiff_pb2

    out = tmp_path / "set.pb"
    done = subprocess.run([sys.executable, "-m", "grpc_tools.protoc", "-Iproto", f"--descriptor_set_out={out}",
                           f"proto/{PROTO}"], cwd=REPO, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    fds = descriptor_pb2.FileDescriptorSet.FromString(out.read_bytes())
    for message in fds.file[0].message_type:  # the Python generator leaves json_name out
        for field in message.field:
            field.ClearField("json_name")
    committed = descriptor_pb2.FileDescriptorProto.FromString(modiff_pb2.DESCRIPTOR.serialized_pb)
    assert fds.file[0] == committed, f"regenerate the stubs: {REGENERATE}"


def test_the_contract_of_api_md():
    """The messages and RPCs API.md fixes, with their field numbers (additions are allowed)."""
    from modiff.v1 import modiff_pb2

    d = modiff_pb2.DESCRIPTOR
    assert d.package == "modiff.v1"
    service = d.services_by_name["MotionService"]
    rpcs = {m.name: (m.input_type.name, m.output_type.name, m.client_streaming, m.server_streaming) for m in service.methods}
    assert rpcs.items() >= {
        "Generate": ("GenerateRequest", "GenerateResponse", False, False),
        "Reconstruct": ("ReconstructRequest", "ReconstructResponse", False, False),
        "StreamGenerate": ("StreamRequest", "StreamResponse", True, True),
        "GetModelInfo": ("GetModelInfoRequest", "ModelInfo", False, False),
        "ListModels": ("ListModelsRequest", "ModelList", False, False),  # "Several models and styles"
    }.items()
    fields = {
        "Pose": {"values": 1}, "Control": {"dx": 1, "dz": 2, "dr": 3}, "RootState": {"x": 1, "z": 2, "heading": 3},
        "History": {"poses": 1, "controls": 2}, "Sampler": {"name": 1, "steps": 2}, "ModelRef": {"name": 1, "version": 2},
        "GenerateRequest": {"session_id": 1, "history": 2, "controls": 3, "seed": 4, "sampler": 5},
        "GenerateResponse": {"session_id": 1, "frames": 2, "trajectory": 3, "seed": 4, "sampler": 5, "model": 6},
        "ReconstructRequest": {"session_id": 1, "poses": 2, "controls": 3, "method": 4, "seed": 5, "sampler": 6},
        "ReconstructResponse": {"session_id": 1, "poses": 2, "filled": 3, "seed": 4, "model": 5, "sampler": 6},
        "JointMask": {"joints": 1}, "StreamRequest": {"start": 1, "controls": 2},
        "StreamStart": {"session_id": 1, "history": 2, "seed": 3, "sampler": 4}, "ControlChunk": {"controls": 1},
        "StreamResponse": {"index": 1, "pose": 2, "root": 3}, "GetModelInfoRequest": {},
        "ModelInfo": {"name": 1, "version": 2, "joints": 3, "parents": 4, "heels": 5, "toes": 6, "fps": 7,
                      "history_frames": 8, "horizon_frames": 9, "pose_dim": 10, "control_dim": 11,
                      "diffusion_steps": 12, "default_sampler": 13},
    }
    several_models = {  # API.md, "Several models and styles"
        "GenerateRequest": {"model": 20, "style": 21}, "ReconstructRequest": {"model": 20},
        "StreamStart": {"model": 20, "style": 21}, "ControlChunk": {"style": 20}, "GetModelInfoRequest": {"model": 1},
        "ModelInfo": {"license": 20, "styles": 21, "default": 22}, "ListModelsRequest": {}, "ModelList": {"models": 1},
    }
    for message, extra in several_models.items():
        fields[message] = {**fields.get(message, {}), **extra}
    for message, expected in fields.items():
        got = {f.name: f.number for f in d.message_types_by_name[message].fields}
        assert {k: got.get(k) for k in expected} == expected, message
    assert d.message_types_by_name["GenerateRequest"].fields_by_name["seed"].has_presence
    assert [f.name for f in d.message_types_by_name["StreamRequest"].oneofs_by_name["kind"].fields] == ["start", "controls"]
