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

__all__ = ["new_registry", "reason_counter", "SensorLabels", "MAX_SENSORS", "WIRE_REASONS", "SpoolCollector"]

MAX_SENSORS = 32

#: The wire's rejection reasons (:mod:`.wire`, :func:`.lifecycle.recv_bounded`).
WIRE_REASONS = ("bad_parts", "bad_signature", "bad_version", "bad_topic", "bad_header", "header_too_large",
                "bad_shape", "oversize", "bad_dtype", "size_mismatch", "bad_sensor", "bad_camera", "too_many_parts",
                "bad_checksum")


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


class SpoolCollector:
    """The reliable encoder's spool and receivers, read at each scrape (the main loop
    owns them; these reads are of sizes and copies, safe from the metrics thread):

    * ``surfpatch_encoder_spool_bytes`` and ``..._spool_entries``: what is stored;
    * ``..._spool_unacked_age_seconds``: since the segment holding the oldest
      unacknowledged record was last written (a lower bound of that record's age;
      0 when every receiver is up to date);
    * ``..._receiver_lag_records{receiver}``: records stored beyond each receiver's
      acknowledgement (the first :data:`MAX_SENSORS` receivers by name, the rest as
      ``other``, their largest lag);
    * ``..._spool_evicted_total`` (unacknowledged records removed for age) and
      ``..._resent_total`` (records sent again to a receiver that came back).
    Gaps the receivers are told of are ``surfpatch_encoder_drops_total{reason="spool_gap"}``."""

    def __init__(self, spool, sender, clock=None):
        import time
        self.spool, self.sender, self.clock = spool, sender, clock or time.time

    def collect(self):
        from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily
        spool = self.spool
        segments = list(spool.segments)
        acks = dict(spool.acks)
        last = spool.durable_seq - 1
        yield GaugeMetricFamily("surfpatch_encoder_spool_bytes", "bytes in the spool",
                                value=sum(segment.size for segment in segments))
        yield GaugeMetricFamily("surfpatch_encoder_spool_entries", "records in the spool",
                                value=sum(len(segment.entries) for segment in segments))
        acked_by_all = min(acks.values()) if acks else last
        behind = [segment for segment in segments if segment.last_seq > acked_by_all]
        yield GaugeMetricFamily("surfpatch_encoder_spool_unacked_age_seconds",
                                "since the segment of the oldest unacknowledged record was written",
                                value=max(0.0, self.clock() - behind[0].written_s) if behind else 0.0)
        lag = GaugeMetricFamily("surfpatch_encoder_receiver_lag_records", "records beyond a receiver's "
                                "acknowledgement", labels=["receiver"])
        names = sorted(acks)
        for name in names[:MAX_SENSORS]:
            lag.add_metric([name], max(0, last - acks[name]))
        if len(names) > MAX_SENSORS:
            lag.add_metric(["other"], max(max(0, last - acks[name]) for name in names[MAX_SENSORS:]))
        yield lag
        yield CounterMetricFamily("surfpatch_encoder_spool_evicted", "unacknowledged records removed for age",
                                  value=spool.counts["evicted"])
        yield CounterMetricFamily("surfpatch_encoder_resent", "records sent again to a receiver that came back",
                                  value=self.sender.resent)
