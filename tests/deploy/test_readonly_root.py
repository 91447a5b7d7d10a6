"""The service runs on a read-only root filesystem, as the image does under compose ``read_only``
and Kubernetes ``readOnlyRootFilesystem``: ``modiff serve`` starts, serves and drains with every
mount read-only except one private tmpfs that is its HOME and TMPDIR.

Where mount namespaces are allowed (root with CAP_SYS_ADMIN, as here and in CI) the kernel
enforces it: ``unshare --mount`` remounts every filesystem read-only for the server alone. Else
the test falls back to a read-only (chmod) bundle and checks that nothing in it changed."""

from __future__ import annotations

import hashlib
import shutil
import stat
import subprocess
import time

import pytest

from tests.deploy.helpers import REPO, generate_once, http_get, running_server, service_env

# Runs as the server's parent: remount everything read-only (this namespace only), mount a tmpfs
# on the one writable directory, prove both, then exec the server.
READ_ONLY_SH = r"""
set -e
awk '{print $2}' /proc/self/mounts | while read -r mp; do
    case "$mp" in /proc*|/sys*|/dev*) continue ;; esac
    mount -o remount,bind,ro "$mp" 2>/dev/null || true
done
mount -t tmpfs -o size=64m,mode=0700 tmpfs "$MODIFF_TEST_WRITABLE"
if touch "$MODIFF_TEST_BUNDLE/.write-probe" 2>/dev/null; then echo "bundle is writable" >&2; exit 97; fi
if touch "$MODIFF_TEST_REPO/.write-probe" 2>/dev/null; then echo "repo is writable" >&2; exit 98; fi
touch "$MODIFF_TEST_WRITABLE/.write-probe" && rm "$MODIFF_TEST_WRITABLE/.write-probe"
exec "$@"
"""


def namespace_wrapper() -> list[str] | None:
    """The unshare wrapper when this machine allows private read-only mounts, else None."""
    unshare = shutil.which("unshare")
    if unshare is None:
        return None
    probe = subprocess.run(
        [unshare, "--mount", "--propagation", "private", "--", "sh", "-c", "mount -o remount,bind,ro / && ! touch /.ro-probe 2>/dev/null"],
        capture_output=True, timeout=30,
    )
    if probe.returncode != 0:
        return None
    return [unshare, "--mount", "--propagation", "private", "--", "sh", "-c", READ_ONLY_SH, "sh"]


def snapshot(root) -> dict[str, tuple[int, int, str]]:
    """path -> (mode, mtime_ns, sha256) of every file and directory below root."""
    out = {}
    for path in sorted(root.rglob("*")) + [root]:
        st = path.lstat()
        digest = hashlib.sha256(path.read_bytes()).hexdigest() if path.is_file() else ""
        out[str(path.relative_to(root))] = (st.st_mode, st.st_mtime_ns, digest)
    return out


@pytest.fixture(scope="module")
def readonly_server(deploy_bundle, tmp_path_factory):
    workdir = tmp_path_factory.mktemp("readonly")
    bundle = workdir / "bundle"
    shutil.copytree(deploy_bundle, bundle)
    for path in [bundle, *bundle.rglob("*")]:  # read-only for everyone, as a mounted volume would be
        path.chmod(path.stat().st_mode & ~(stat.S_IWUSR | stat.S_IWGRP | stat.S_IWOTH))
    writable = workdir / "writable"
    writable.mkdir()
    wrapper = namespace_wrapper()
    env = service_env(writable, MODIFF_TEST_WRITABLE=str(writable), MODIFF_TEST_BUNDLE=str(bundle),
                      MODIFF_TEST_REPO=str(REPO))
    before = snapshot(bundle)
    with running_server(bundle, workdir, env=env, wrapper=wrapper, cwd=writable) as server:
        server.enforced = wrapper is not None
        server.bundle = bundle
        server.writable = writable
        server.bundle_before = before
        yield server
    for path in [bundle, *bundle.rglob("*")]:
        path.chmod(path.stat().st_mode | stat.S_IWUSR)  # so pytest can clean up


def test_serves_on_a_read_only_root(readonly_server):
    assert http_get(readonly_server.base + "/healthz")[0] == 200
    assert http_get(readonly_server.base + "/readyz")[0] == 200
    status, body = http_get(readonly_server.base + "/metrics")
    assert status == 200 and b"modiff_" in body
    generate_once(readonly_server, frames=3)
    assert readonly_server.proc.poll() is None
    if readonly_server.enforced:
        # The server's own mount table: / read-only, its TMPDIR a tmpfs.
        mounts = open(f"/proc/{readonly_server.proc.pid}/mounts").read().splitlines()
        root = [m.split() for m in mounts if m.split()[1] == "/"]
        assert root and all("ro" in m[3].split(",") for m in root), root
        assert [m for m in mounts if m.split()[1] == str(readonly_server.writable) and m.split()[2] == "tmpfs"], mounts


def test_bundle_unchanged(readonly_server):
    generate_once(readonly_server, frames=2, session_id="ro-2")
    assert snapshot(readonly_server.bundle) == readonly_server.bundle_before


def test_sigterm_drains_and_exits_cleanly(readonly_server):
    """STOPSIGNAL SIGTERM: the service exits 0 well within its grace (3 s here) + margin."""
    start = time.monotonic()
    code = readonly_server.stop(timeout=20)
    elapsed = time.monotonic() - start
    assert code == 0, f"exit code after SIGTERM: {code} (None: had to SIGKILL)\n{readonly_server.log_tail()}"
    assert elapsed < 3 + 10, f"took {elapsed:.1f} s to stop"
