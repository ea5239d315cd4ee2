"""More than one machine: the gateway, workers and alert consumer on NATS JetStream.

Nothing outside this package imports it, so the single-process daemon never needs NATS.
"""
