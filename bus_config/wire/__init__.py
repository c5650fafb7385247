"""The wire: key expressions, the protobuf schema, and the codec that validates every payload."""
