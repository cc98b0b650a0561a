"""The wire format: Zenoh keys (ports) and validated msgpack messages."""
