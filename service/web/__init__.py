"""The web layer: the FastAPI app's routes, dependencies, middleware, problem handlers and OpenAPI."""
