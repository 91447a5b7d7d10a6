"""FastAPI as meant: typed bodies and response models in the generated OpenAPI document, 415 for
a non-JSON content type, and /docs that works offline (its assets come from the package)."""

from __future__ import annotations

import re

import pytest

from service_support import generate_body


async def test_openapi_is_generated_from_the_models(http_app):
    async with http_app() as (app, client):
        doc = (await client.get("/openapi.json")).json()
        paths, schemas = doc["paths"], doc["components"]["schemas"]
        for path, request, response in (("/generate", "GenerateRequest", "GenerateResponse"),
                                        ("/reconstruct", "ReconstructRequest", "ReconstructResponse")):
            op = paths[path]["post"]
            assert op["requestBody"]["required"] is True
            assert op["requestBody"]["content"]["application/json"]["schema"] == {"$ref": f"#/components/schemas/{request}"}
            assert op["responses"]["200"]["content"]["application/json"]["schema"] == {"$ref": f"#/components/schemas/{response}"}
            for status in ("415", "422", "429", "503"):
                assert op["responses"][status]["content"]["application/json"]["schema"] == {"$ref": "#/components/schemas/ErrorBody"}
        # Every JSON route declares its response model (nothing is an untyped dict).
        for path, method, name in (("/model", "get", "ModelInfoResponse"), ("/healthz", "get", "HealthResponse"),
                                   ("/readyz", "get", "ReadyResponse")):
            assert paths[path][method]["responses"]["200"]["content"]["application/json"]["schema"] == {
                "$ref": f"#/components/schemas/{name}"}
        assert set(schemas["GenerateRequest"]["required"]) == {"session_id", "history", "controls"}


@pytest.mark.parametrize("content_type", ["text/plain", "application/x-www-form-urlencoded", "application/xml"])
async def test_a_json_body_with_another_content_type_is_415(http_app, content_type):
    async with http_app() as (app, client):
        import json

        body = json.dumps(generate_body(app.state.engine, frames=1)).encode()
        r = await client.post("/generate", content=body, headers={"content-type": content_type})
        assert r.status_code == 415, r.text
        err = r.json()
        assert err["code"] == "unsupported_media_type" and err["message"].startswith("content-type: expected application/json")
        ok = await client.post("/generate", content=body, headers={"content-type": "application/json; charset=utf-8"})
        assert ok.status_code == 200
        assert (await client.post("/generate", content=body)).status_code == 200  # no type at all: JSON, as before


async def test_readiness_and_auth_come_before_the_content_type(http_app, make_settings):
    async with http_app(api_key="k" * 16) as (app, client):
        r = await client.post("/generate", content=b"x", headers={"content-type": "text/plain"})
        assert r.status_code == 401
        app.state.engine.begin_drain()
        r = await client.post("/generate", content=b"x", headers={"content-type": "text/plain",
                                                                    "authorization": "Bearer " + "k" * 16})
        assert r.status_code == 503


async def test_docs_work_offline(http_app):
    """/docs loads Swagger UI from this server only: every script, stylesheet and icon it names
    is a local path that answers 200 (no CDN: the service may run where nothing else is reachable)."""
    async with http_app() as (app, client):
        page = await client.get("/docs")
        assert page.status_code == 200 and "SwaggerUIBundle" in page.text
        assets = re.findall(r'(?:src|href)="([^"]+)"', page.text)
        urls = re.findall(r"url: '([^']+)'", page.text)
        assert assets and "/openapi.json" in urls
        for asset in assets:
            assert asset.startswith("/"), f"/docs loads {asset} from elsewhere"
            r = await client.get(asset)
            assert r.status_code == 200 and len(r.content) > 1000, asset
        js = next(a for a in assets if a.endswith(".js"))
        assert "SwaggerUIBundle" in (await client.get(js)).text
