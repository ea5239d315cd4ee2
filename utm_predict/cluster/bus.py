"""The connection to NATS and the streams and buckets every cluster command relies on.

Whichever command starts first creates them; the others find them as they are. The settings
come from the config's `cluster` section, so that all three commands agree.
"""

from __future__ import annotations

import logging

import nats
from nats.js import JetStreamContext
from nats.js.api import KeyValueConfig, StorageType, StreamConfig
from nats.js.errors import BadRequestError
from nats.js.kv import KeyValue

from utm_predict.cluster import wire
from utm_predict.config import Cluster

log = logging.getLogger("utm_predict.cluster")

# JetStream drops a second message with the same id within this window: a worker that takes over
# a cell republishes the alert events it rebuilds, and only the ones never published get through.
DEDUP_WINDOW_S = 600.0
ALERT_STREAM_AGE_S = 7 * 24 * 3600.0


async def connect(url: str, name: str) -> tuple[nats.NATS, JetStreamContext]:
    """A client that keeps reconnecting while the server restarts, and its JetStream context."""
    async def error(exc: Exception) -> None:
        log.warning("NATS: %s", exc)

    client = await nats.connect(url, name=name, max_reconnect_attempts=-1, reconnect_time_wait=0.5,
                                error_cb=error, connect_timeout=5)
    return client, client.jetstream()


async def ensure(js: JetStreamContext, settings: Cluster) -> tuple[KeyValue, KeyValue, KeyValue]:
    """The input and alert streams, and the cells, leases and progress buckets (created where missing)."""
    await _stream(js, StreamConfig(name=wire.IN_STREAM, subjects=[wire.in_subject("*")],
                                   max_age=settings.stream_age_s, storage=StorageType.FILE))
    await _stream(js, StreamConfig(name=wire.ALERT_STREAM, subjects=[wire.alert_subject("*")],
                                   max_age=ALERT_STREAM_AGE_S, duplicate_window=DEDUP_WINDOW_S,
                                   storage=StorageType.FILE))
    cells = await _bucket(js, KeyValueConfig(bucket=wire.CELLS_BUCKET, storage=StorageType.FILE))
    leases = await _bucket(js, KeyValueConfig(bucket=wire.LEASES_BUCKET, ttl=settings.lease_s,
                                              storage=StorageType.FILE))
    progress = await _bucket(js, KeyValueConfig(bucket=wire.PROGRESS_BUCKET, storage=StorageType.FILE))
    return cells, leases, progress


async def _stream(js: JetStreamContext, config: StreamConfig) -> None:
    try:
        await js.add_stream(config)
    except BadRequestError:  # it exists with other settings: these are the config's
        await js.update_stream(config)


async def _bucket(js: JetStreamContext, config: KeyValueConfig) -> KeyValue:
    try:
        return await js.create_key_value(config)
    except BadRequestError:
        return await js.key_value(config.bucket)
