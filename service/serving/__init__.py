"""The logic behind each endpoint, between the HTTP layer and the pool and cache (routers stay HTTP only)."""
