"""The HTTP routers: parse, call the domain layer, return."""
