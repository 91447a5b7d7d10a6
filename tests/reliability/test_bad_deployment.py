"""Bad deployments fail fast: ``modiff serve`` exits non-zero at once with a message naming the file
and the problem. (tests/service/test_serve_process.py already covers a corrupted decoder.onnx whose
hash no longer matches; here every other way a bundle can be wrong, through the real command.)"""

from __future__ import annotations

import hashlib
import json
import shutil
import time

import pytest

from reliability_support import TRIED
from tests.fixtures.live import Server


def _copy(src, dst):
    shutil.copytree(src, dst)
    return dst


def _rewrite_manifest(bundle, edit):
    path = bundle / "manifest.json"
    m = json.loads(path.read_text())
    edit(m)
    path.write_text(json.dumps(m))


def _corrupt_onnx_with_matching_hash(bundle):
    (bundle / "encoder.onnx").write_bytes(b"\x08\x07garbage that is not a protobuf graph")
    digest = hashlib.sha256((bundle / "encoder.onnx").read_bytes()).hexdigest()
    _rewrite_manifest(bundle, lambda m: m["encoder"].__setitem__("sha256", digest))


CASES = {
    # name: (how to break a copy of a good bundle, words the message must contain)
    "missing_bundle_dir": (lambda b: shutil.rmtree(b), ["bundle directory not found"]),
    "missing_manifest": (lambda b: (b / "manifest.json").unlink(), ["manifest.json"]),
    "manifest_not_json": (lambda b: (b / "manifest.json").write_text("{not json"), ["manifest.json"]),
    "missing_decoder": (lambda b: (b / "decoder.onnx").unlink(), ["decoder.onnx"]),
    "hash_mismatch": (lambda b: (b / "encoder.onnx").write_bytes((b / "encoder.onnx").read_bytes() + b"\0"),
                      ["encoder.onnx", "sha256"]),
    "corrupt_onnx_matching_hash": (_corrupt_onnx_with_matching_hash, ["encoder.onnx"]),
    "newer_format": (lambda b: _rewrite_manifest(b, lambda m: m.__setitem__("format_version", 99)),
                     ["manifest.json", "format"]),
}


@pytest.mark.parametrize("case", list(CASES))
def test_bad_bundle_fails_fast_naming_the_file(service_bundle_dir, tmp_path, case, caplog):
    """``modiff serve`` (its CLI entry, in process: both servers bind, then the load fails) returns 2."""
    import argparse
    import logging

    from service import cli

    breaker, words = CASES[case]
    bundle = _copy(service_bundle_dir, tmp_path / "bundle")
    breaker(bundle)
    args = argparse.Namespace(bundle=str(bundle), host="127.0.0.1", port=0, grpc_port=0, log_level="INFO")
    caplog.set_level(logging.INFO)
    t0 = time.monotonic()
    code = cli.run(args)
    TRIED[f"deployment/{case}"] += 1
    assert code == 2
    assert time.monotonic() - t0 < 20
    line = next((r.getMessage() for r in caplog.records if "cannot load the bundle" in r.getMessage()), "")
    assert line, caplog.text[-2000:]
    for word in words:
        assert word in line, (word, line)
    assert "Traceback" not in caplog.text


def test_bad_bundle_process_exits_non_zero(service_bundle_dir, tmp_path):
    """The real process: a manifest from a newer format, exit code 2 within seconds, no traceback."""
    bundle = _copy(service_bundle_dir, tmp_path / "bundle")
    CASES["newer_format"][0](bundle)
    server = Server(bundle, log_path=tmp_path / "serve.log")
    t0 = time.monotonic()
    server.start(wait_ready=False)
    try:
        code = server.proc.wait(60)
    finally:
        server.stop()
    text = server.log_text()
    assert code == 2 and time.monotonic() - t0 < 60, text[-2000:]
    assert "manifest.json" in text and "format" in text and "Traceback" not in text
