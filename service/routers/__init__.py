"""HTTP routers, one module per resource: generate, reconstruct, model, ops (health, metrics)."""
