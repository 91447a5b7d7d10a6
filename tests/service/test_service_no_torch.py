"""The service imports, builds its app and serves a request with torch made unimportable."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]

GUARD = textwrap.dedent("""
    import sys
    class _Block:
        def find_spec(self, name, path=None, target=None):
            if name == "torch" or name.startswith("torch.") or name == "model.nn" or name.startswith("model.nn."):
                raise ImportError(f"blocked import of {name} (the service must not need it)")
            return None
    sys.meta_path.insert(0, _Block())
""")

SCRIPT = textwrap.dedent("""
    import asyncio, sys
    import httpx
    bundle = sys.argv[1]
    import service.app, service.cli, service.server, service.grpc_server  # every module of the service
    from service.app import create_app
    from service.settings import Settings

    async def main():
        app = create_app(Settings(bundle=bundle, warmup=True, intra_op_threads=1))
        async with app.router.lifespan_context(app):
            transport = httpx.ASGITransport(app=app)
            async with httpx.AsyncClient(transport=transport, base_url="http://t") as client:
                body = app.state.engine.example_generate_request(frames=2)
                r = await client.post("/generate", json=body)
                assert r.status_code == 200, r.text
        server = service.grpc_server.create_grpc_server(app.state.engine, app.state.settings, port=0)
        await server.stop(0)

    asyncio.run(main())
    blocked = [m for m in sys.modules if m == "torch" or m.startswith("torch.") or m.startswith("model.nn")]
    assert not blocked, blocked
    print("ok")
""")


def test_service_runs_without_torch(service_bundle_dir, tmp_path):
    (tmp_path / "guard").mkdir()
    (tmp_path / "guard" / "sitecustomize.py").write_text(GUARD)
    env = {k: v for k, v in os.environ.items() if not k.startswith("MODIFF_")}
    env["PYTHONPATH"] = os.pathsep.join([str(tmp_path / "guard"), str(REPO), env.get("PYTHONPATH", "")])
    probe = subprocess.run([sys.executable, "-c", "import torch"], env=env, capture_output=True, text=True, cwd=REPO)
    assert probe.returncode != 0 and "blocked import of torch" in probe.stderr
    done = subprocess.run([sys.executable, "-c", SCRIPT, str(service_bundle_dir)], env=env, capture_output=True,
                          text=True, cwd=REPO, timeout=120)
    assert done.returncode == 0 and done.stdout.strip().endswith("ok"), done.stderr[-3000:]
