"""Serving a trained policy to a robot: WebSocket + msgpack server, wire format and helpers."""
