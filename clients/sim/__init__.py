"""Headless closed-loop simulator: a procedural road world, its front camera, a bike and a rider around the service."""
