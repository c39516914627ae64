"""The HTTP layer: one router per endpoint, the contract's schemas, error handling and middleware."""
