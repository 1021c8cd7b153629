"""The daemons' Prometheus metrics, named and shaped as Prometheus asks.

* Names are ``surfpatch_<daemon>_<what>[_<unit>]``; counters get ``_total`` from the
  client, so bytes counters read ``..._received_bytes_total``.
* Every reason a daemon knows is a label value from the start (at 0), so ``rate()`` and
  alerts see a series before its first event.
* ``sensor`` labels are bounded: the first :data:`MAX_SENSORS` sensors get their own,
  later ones share ``other``, so a flood of sensor names cannot grow the registry.
* Each registry has the process and platform collectors and
  ``surfpatch_build_info{daemon, version, codec_id}``; no ``_created`` series.
"""

from importlib import metadata

__all__ = ["new_registry", "reason_counter", "SensorLabels", "MAX_SENSORS", "WIRE_REASONS"]

MAX_SENSORS = 32

#: The wire's rejection reasons (:mod:`.wire`, :func:`.lifecycle.recv_bounded`).
WIRE_REASONS = ("bad_parts", "bad_signature", "bad_version", "bad_topic", "bad_header", "header_too_large",
                "bad_shape", "oversize", "bad_dtype", "size_mismatch", "bad_sensor", "bad_camera", "too_many_parts")


def new_registry(daemon, codec_id=""):
    """A registry of the daemon's own, with the process, platform and build metrics."""
    from prometheus_client import CollectorRegistry, Gauge, PlatformCollector, ProcessCollector
    from prometheus_client import disable_created_metrics
    disable_created_metrics()
    registry = CollectorRegistry()
    ProcessCollector(registry=registry)
    PlatformCollector(registry=registry)
    build = Gauge("surfpatch_build_info", "the surfpatch daemon running, its version and codec",
                  ["daemon", "version", "codec_id"], registry=registry)
    try:
        version = metadata.version("surfpatch")       # the installed distribution's (the app's own __version__)
    except metadata.PackageNotFoundError:
        version = "unknown"
    build.labels(daemon, version, codec_id).set(1)
    return registry


def reason_counter(name, documentation, reasons, registry):
    """A counter labelled by ``reason``, every known reason present at 0."""
    from prometheus_client import Counter
    counter = Counter(name, documentation, ["reason"], registry=registry)
    for reason in reasons:
        counter.labels(reason)
    return counter


class SensorLabels:
    """The ``sensor`` label value of each sensor: its own name for the first
    :data:`MAX_SENSORS`, ``other`` after that."""

    def __init__(self, limit=MAX_SENSORS):
        self.limit = limit
        self._known = set()

    def __call__(self, sensor):
        if sensor in self._known:
            return sensor
        if len(self._known) < self.limit:
            self._known.add(sensor)
            return sensor
        return "other"
