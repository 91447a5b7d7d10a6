"""Request and response models of the public API, one module per resource (as ``service/routers``).

The request models check everything a client can get wrong, once, for both transports: JSON
types (pydantic; FastAPI runs it on the body), session ids, seeds and names (each model's
validator), then, in ``to_spec(limits)``, what depends on the loaded model: sampler steps,
finiteness as float32 (so ``1e308`` is rejected), pose and control lengths, history length,
frame limits, and that a reconstruction observes something. ``to_spec`` returns the numpy
``*Spec`` the engine takes; nothing downstream checks the same things again.

Every failure is an ``InvalidRequest`` whose messages read ``field.path[i]: expected ..., got ...``,
for example ``history.poses[3]: expected 63 numbers, got 60``.

- ``common``: shared field types and checks, ``ModelLimits``, ``SamplerIn`` / ``SamplerOut`` (a
  sampler as JSON; ``check_sampler`` gives the runtime's ``SamplerSpec``), ``ModelRef``, ``ErrorBody``
- ``controls``: ``controls`` as rows or command segments (``CommandIn``, ``controls_to_array``)
- ``generate``, ``reconstruct``, ``stream``, ``export`` (``POST /bvh``): each resource's request,
  its spec and its response
- ``model`` (``GET /model``), ``ops`` (``/healthz``, ``/readyz``): response models
- ``validation``: pydantic errors as the API's messages, ``parse_model`` / ``parse_request``
"""
