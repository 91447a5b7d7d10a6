"""``RestClient``: the service over HTTP (``urllib``) and its ``/v1/stream`` WebSocket."""

from __future__ import annotations

import http.client
import json
import time
import urllib.error
import urllib.parse
import urllib.request

import numpy as np

from modiff.client import errors, inputs, tls
from modiff.client.inputs import DEFAULT_SESSION_ID
from modiff.client.types import Generation, History, ModelInfo, ModelRef, Reconstruction, Sampler, Skeleton, served
from modiff.client.ws import WebSocketStream

USER_AGENT = "modiff-client/1"


def model_info(d: dict, default: bool | None = None) -> ModelInfo:
    """A ``GET /model`` or ``/v1/models`` object as a ``ModelInfo`` (``default``: when the server does not say)."""
    sk = d["skeleton"]
    return ModelInfo(
        name=d["name"], version=d["version"], default=bool(d.get("default", default)), license=d.get("license"),
        styles=tuple(d.get("styles") or ()),
        skeleton=Skeleton(joints=tuple(sk["joints"]), parents=tuple(sk["parents"]), heels=tuple(sk.get("heels", ())),
                          toes=tuple(sk.get("toes", ())), name=sk.get("name")),
        fps=float(d["fps"]), history_frames=int(d["history_frames"]), horizon_frames=int(d["horizon_frames"]),
        pose_dim=int(d["pose_dim"]), control_dim=int(d["control_dim"]), diffusion_steps=int(d["diffusion_steps"]),
        default_sampler=Sampler.of(d["default_sampler"]), foot_lock=d.get("foot_lock") not in (None, False), raw=d,
    )


def _rows(rows: list, dtype=np.float32) -> np.ndarray:
    a = np.asarray(rows, dtype)
    return a.reshape(len(rows), -1) if len(rows) else a.reshape(0, 0)


class RestClient:
    """The service at ``base_url`` (``http://host:8000``), over HTTP and its WebSocket.

    Args:
        base_url: the server's HTTP address (a path prefix, behind a proxy, is kept).
        api_key: sent as ``Authorization: Bearer <key>`` when given.
        timeout_s: seconds each request (and a stream's opening) may take; past it ``DeadlineExceeded``.
        root_certificates: for ``https``: PEM bytes, text or file path to trust (None: the system's).
        ssl_context: an ``ssl.SSLContext`` to use instead.
    """

    def __init__(self, base_url: str, api_key: str | None = None, timeout_s: float = 30.0,
                 root_certificates=None, ssl_context=None) -> None:
        scheme = urllib.parse.urlsplit(base_url).scheme
        if scheme not in ("http", "https"):
            raise ValueError(f"base_url: expected an http:// or https:// URL, got {base_url!r}")
        self.base_url = base_url.rstrip("/")
        self.api_key = api_key
        self.timeout_s = timeout_s
        self._ssl = ssl_context or tls.ssl_context(root_certificates)
        self._legacy: bool | None = None  # True: a server from before GET /v1/models

    # ------------------------------------------------------------------ plumbing

    def _headers(self) -> dict:
        return {"User-Agent": USER_AGENT, **({"Authorization": f"Bearer {self.api_key}"} if self.api_key else {})}

    def _request(self, method: str, path: str, body: dict | None = None):
        """The JSON answer of one request, or the typed error of the server's answer."""
        data = None if body is None else json.dumps(body).encode()
        headers = {"Accept": "application/json", **self._headers(),
                   **({"Content-Type": "application/json"} if data is not None else {})}
        request = urllib.request.Request(self.base_url + path, data=data, headers=headers, method=method)
        try:
            with urllib.request.urlopen(request, timeout=self.timeout_s, context=self._ssl) as response:
                raw = response.read()
        except urllib.error.HTTPError as e:
            with e:
                raw = e.read()
            try:
                body = json.loads(raw)
            except ValueError:
                body = raw.decode("utf-8", "replace")
            raise errors.from_http(e.code, body, e.headers) from None
        except urllib.error.URLError as e:
            if isinstance(e.reason, TimeoutError):
                raise errors.DeadlineExceeded(f"{method} {path}: no answer within {self.timeout_s} s") from None
            raise errors.Unavailable(f"cannot reach {self.base_url}: {e.reason}") from None
        except TimeoutError:
            raise errors.DeadlineExceeded(f"{method} {path}: no answer within {self.timeout_s} s") from None
        except (ConnectionError, http.client.HTTPException) as e:
            raise errors.Unavailable(f"{method} {path}: the connection failed: {e!r}") from None
        try:
            return json.loads(raw)
        except ValueError:
            raise errors.ModiffError(f"{method} {path}: expected a JSON answer, got {raw[:80]!r}") from None

    def close(self) -> None:
        """Nothing to free (each request has its own connection); for symmetry with ``GrpcClient``."""

    def __enter__(self) -> "RestClient":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------------ health

    def ready(self) -> bool:
        """Whether the server is ready (``GET /readyz`` is 200)."""
        try:
            self._request("GET", "/readyz")
            return True
        except errors.ModiffError:
            return False

    def wait_ready(self, timeout_s: float = 60.0, interval_s: float = 0.25) -> None:
        """Poll ``GET /readyz`` until the model is loaded; ``Unavailable`` after ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        while not self.ready():
            if time.monotonic() > deadline:
                raise errors.Unavailable(f"{self.base_url} was not ready within {timeout_s:g} s")
            time.sleep(interval_s)

    # ------------------------------------------------------------------ models

    def models(self) -> list[ModelInfo]:
        """Every served model (``GET /v1/models``); a server from before several models: its one model."""
        try:
            listed = self._request("GET", "/v1/models")
        except errors.NotFound:
            self._legacy = True
            return [self.model()]
        self._legacy = False
        return [model_info(d) for d in listed["models"]]

    def model(self, name: str | None = None) -> ModelInfo:
        """One model: the default (``GET /model``) or ``name`` (``GET /v1/models/{name}``; ``NotFound``
        naming the served models for a name the server does not serve)."""
        if name is None:
            return model_info(self._request("GET", "/model"), default=True)
        try:
            return model_info(self._request("GET", "/v1/models/" + urllib.parse.quote(name, safe="")))
        except errors.NotFound as e:
            if self._legacy is None:
                self.models()
            if not self._legacy:
                raise e from None
            return served(self.models(), name)

    # ------------------------------------------------------------------ work

    def generate(self, controls, history=None, *, session_id: str = DEFAULT_SESSION_ID, model: str | None = None,
                 style: str | None = None, seed: int | None = None, sampler=None,
                 foot_lock: bool | None = None) -> Generation:
        """Frames that follow ``history`` under ``controls`` (``POST /generate``).

        Args:
            controls: one ``[dx, dz, dr]`` per frame to generate (array-like (N, 3)), or command
                segments (dicts or ``Command``: ``{"command": "walk", "frames": 40}``).
            history: a ``History``, ``{"poses", "controls"}`` or ``(poses, controls)``: at least
                ``history_frames`` poses and their controls. Required.
            session_id: keys the request; without ``seed`` it derives the seed (same request, same frames).
            model, style: a served model's name and one of its styles (absent: the defaults).
            seed: an integer in [0, 2^53). sampler: ``"ddim:10"``, ``{"name", "steps"}`` or ``Sampler``.
            foot_lock: pin planted heels (absent: the model's choice).
        Returns:
            ``Generation``: ``frames`` (N, P), ``trajectory`` (N, 3), the seed, sampler and model used.
        """
        h = inputs.required_history(history, "the server publishes no default pose for a generation")
        s = Sampler.of(sampler)
        body = {"session_id": session_id, "history": inputs.history(h), "controls": inputs.controls(controls),
                **inputs.optional(seed=seed, sampler=s and s.to_dict(), foot_lock=foot_lock, model=model, style=style)}
        d = self._request("POST", "/generate", body)
        return Generation(frames=_rows(d["frames"]), trajectory=_rows(d["trajectory"]).reshape(-1, 3), seed=int(d["seed"]),
                          sampler=Sampler.of(d["sampler"]), model=ModelRef(**d["model"]), session_id=d["session_id"])

    def reconstruct(self, poses, controls, method: str = "paper", *, model: str | None = None, seed: int | None = None,
                    sampler=None, session_id: str = DEFAULT_SESSION_ID) -> Reconstruction:
        """Fill the missing values of ``poses`` (``POST /reconstruct``).

        Args:
            poses: (F, P) array-like, NaN or None where a value is missing (a joint is missing when
                any of its three is); a frame may be all missing.
            controls: one ``[dx, dz, dr]`` per frame (F, 3).
            method: ``"paper"`` (generate forward, reverse time, fill the holes) or ``"inpaint"``.
        Returns:
            ``Reconstruction``: ``poses`` (F, P) with observed values unchanged, ``filled`` (F, J) bool.
        """
        s = Sampler.of(sampler)
        body = {"session_id": session_id, "poses": inputs.rows(poses, missing_as_none=True),
                "controls": inputs.controls(controls), "method": method,
                **inputs.optional(seed=seed, sampler=s and s.to_dict(), model=model)}
        d = self._request("POST", "/reconstruct", body)
        return Reconstruction(poses=_rows(d["poses"]), filled=_rows(d["filled"], bool), seed=int(d["seed"]),
                              sampler=Sampler.of(d["sampler"]), model=ModelRef(**d["model"]), session_id=d["session_id"])

    def stream(self, history=None, *, model: str | None = None, style: str | None = None,
               session_id: str = DEFAULT_SESSION_ID, seed: int | None = None, sampler=None,
               lookahead: int | None = None, foot_lock: bool | None = None,
               timeout_s: float | None = None) -> WebSocketStream:
        """Open a stream on ``/v1/stream`` (see ``modiff.client.stream.Stream``): admitted, or the
        server's refusal raised. Without ``history`` the stream starts standing in the model's mean
        pose. ``timeout_s``: the stream's deadline (None: none), past it ``DeadlineExceeded``."""
        h = History.of(history)
        s = Sampler.of(sampler)
        start = {"session_id": session_id, **({"history": inputs.history(h)} if h is not None else {}),
                 **inputs.optional(seed=seed, sampler=s and s.to_dict(), lookahead=lookahead, foot_lock=foot_lock,
                                   model=model, style=style)}
        parts = urllib.parse.urlsplit(self.base_url)
        url = urllib.parse.urlunsplit(("wss" if parts.scheme == "https" else "ws", parts.netloc,
                                       parts.path + "/v1/stream", "", ""))
        return WebSocketStream(url, start, self._headers(), self._ssl, self.timeout_s, deadline_s=timeout_s)
