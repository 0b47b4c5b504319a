"""The aggregation server: gRPC transport -> federation service -> pure strategies and storage."""
