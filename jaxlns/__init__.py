"""jaxlns: trajectory planning through unions of convex safe regions (SPEC.md)."""
