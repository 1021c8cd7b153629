"""Reliable delivery over ROUTER/DEALER: the encoder's sender, the receiver's side.

The encoder binds a ROUTER; each receiver connects a DEALER and names itself in its
hello, so a receiver that restarts is the same peer.  The protocol (envelope layout in
:mod:`.wire`)::

    receiver                                  encoder (spool: epoch, seqs 0, 1, ...)
       hello (last delivered, credit,  --->   resend from there
              its size limit, name)
                                       <---   start (epoch, first seq, the encoder's
                                              record limit); a receiver with no
                                              position in this epoch starts there
                                       <---   rec (epoch, seq, record) ... at most
                                              `credit` beyond the last ack
                                       <---   gap (first, last, reason): seqs the spool
                                              lost, or records over the receiver's limit
       ack (last delivered, credit)    --->   cumulative; the spool may trim

* The sender sends only durable entries (committed to the spool), in seq order, and
  never more than ``credit`` records beyond a receiver's acknowledgement.
* A hello restarts the receiver's stream at the seq after the one it names: on
  reconnect everything unacknowledged is sent again.  A receiver says hello when it
  starts and whenever it has heard nothing for ``hello_s`` while it expects data, so
  an encoder restart (which forgets its peers) costs at most that.
* The receiver delivers a record only when it is the next seq of its epoch;
  anything at or below its position is a duplicate (counted, acknowledged again, not
  delivered), anything beyond, or of an epoch it was not started in, means a loss in
  transit (it says hello to be resent from its position).  Its position survives a
  restart when the caller persists it (the receiver daemon keeps a checkpoint).  A
  ``start`` of another epoch than the one it has a position in is reported: the spool
  it had records of is gone, with whatever it had not yet delivered.

**Nobody is trusted** (:class:`ReliableSender`):

* *Who* a receiver is comes from its CURVE key when CURVE is on (the ZAP user id, named
  by its key file in the clients folder); a name it claims is then ignored.  Without
  CURVE the claimed name is all there is, and the encoder must be started with
  ``--allow-unauthenticated``.
* A second connection claiming a receiver heard within ``live_s`` is refused (counted
  ``identity_in_use``) unless it proved the same key; after that it takes over.
* A hello or ack naming a seq the spool never issued, or one it issued since it opened
  but never sent that receiver, is refused (``bad_seq``): an ack changes nothing, a
  hello is started at the seq the spool opened at, with a start that says so.  That is
  how a spool restored from a backup or a VM snapshot (same epoch, older seqs) is
  found: its receivers come back with seqs it has not sent them.  They report it
  (``rollback``) and take the seqs from there on as the new records they are; 0.6's
  took them for duplicates of what they had, and lost them silently.  (A restored
  spool that opens again before its receivers come back is not found: what it issued
  before that second opening is taken for duplicates.)
* A receiver the spool keeps records for is declared (``--receivers``) or expires after
  ``ttl_s`` without a word (``live_s`` while the spool is full), so a ghost that acked
  once cannot pin the spool.
* The records in flight are bounded per receiver (its credit) and in total
  (``max_unacked``, shared out among the receivers), and at most ``max_receivers``
  are known at once.
"""

import errno
import logging
import time
from collections import OrderedDict
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from .wire import NAME, NO_SEQ, START_BELOW, Parts, WireError, pack_delivery, unpack_delivery, unpack_parts

if TYPE_CHECKING:
    import zmq

    from .spool import Spool

__all__ = ["ReliableSender", "ReliableReceiver", "Peer", "describe_event"]

#: Receiver names the sender remembers having started since the spool opened.  A name
#: forgotten (a flood of names) that comes back claiming a seq of this opening is taken
#: for a restored spool's receiver: it is sent records again (duplicates), not lost.
STARTED_NAMES = 4096


@dataclass
class Peer:
    route: bytes               # the ROUTER's routing id of its connection now
    acked: int                 # last seq acknowledged (-1: none)
    next_seq: int              # next seq to send
    credit: int
    max_bytes: int             # the largest record it takes (0: the encoder's limit)
    heard_s: float             # when it last spoke (monotonic)
    start: bool = False        # a start message is due before the next record
    below: bool = False        # its hello named a seq this spool did not send it (the start says so)
    gone: bool = False         # its connection has closed (a send was refused)


class ReliableSender:
    """The encoder's side: a ROUTER socket and the spool.

    ``names`` maps a CURVE user id (a Z85 key) to the receiver it is (None: no CURVE,
    names as claimed).  ``declared`` receivers are kept for ever; others expire after
    ``ttl_s`` of silence.  ``max_record_bytes`` is the encoder's own limit, sent in
    every start."""

    def __init__(self, socket: "zmq.Socket[bytes]", spool: "Spool",
                 count: "Callable[..., object]" = lambda kind, reason, message=None, **fields: None,
                 max_credit: int = 1024, names: "Callable[[str], str | None] | None" = None,
                 declared: "Iterable[str]" = (), ttl_s: float = 3600.0, live_s: float = 5.0, max_unacked: int = 4096,
                 max_receivers: int = 256, max_record_bytes: int = 0, clock: "Callable[[], float]" = time.monotonic,
                 log: "Callable[[str], object] | None" = None) -> None:
        self.socket = socket
        self.spool = spool
        self.count = count
        self.max_credit = max_credit
        self.names = names
        self.declared = set(declared)
        self.ttl_s, self.live_s = ttl_s, live_s
        self.max_unacked, self.max_receivers = max_unacked, max_receivers
        self.max_record_bytes = max_record_bytes
        self.clock = clock
        self.log = log or (lambda message: None)
        self.peers: "dict[str, Peer]" = {}                     # receiver name -> Peer
        self.started: "OrderedDict[str, None]" = OrderedDict()  # names sent a start since the spool opened
        self.resent = 0               # records sent again after a hello moved a receiver back
        self._opened_s = clock()      # receivers in acks.json from before are given a ttl from here
        for name in self.declared:
            self.spool.acks.setdefault(name, -1)        # kept for it from the start

    # ------------------------------------------------------------ who is speaking
    def _identity(self, route, message, user_id):
        """The receiver a message is from, or None (refused and counted)."""
        if self.names is not None:
            name = self.names(user_id) if user_id else None
            if name is None:
                self.count("error", "bad_identity", "a delivery message from a connection with no known CURVE key")
            return name
        if message.name is not None:
            return message.name
        for name, peer in self.peers.items():           # an ack names no one: its connection does
            if peer.route == route:
                return name
        claimed = route.decode("ascii", "replace")
        if NAME.match(claimed):
            return claimed                               # a 0.3 receiver: its routing id is its name
        self.count("error", "bad_identity", f"a {message.kind} from a connection that said no hello with a name")
        return None

    def _admit(self, name, route, proved):
        """Whether ``route`` may speak for ``name`` now."""
        peer = self.peers.get(name)
        if peer is None:
            if len(self.peers) >= self.max_receivers and name not in self.declared:
                self.count("error", "too_many_receivers", f"receiver {name!r} refused: "
                                                          f"{self.max_receivers} receivers are known already")
                return False
            return True
        if peer.route == route:
            return True
        if proved or self.clock() - peer.heard_s > self.live_s or not self._send(peer, self._start(peer)):
            # Its key says so, or the old connection is silent, or gone: the ROUTER
            # (ROUTER_MANDATORY) refuses a send to a connection that has closed.
            self.log(f"receiver {name!r} came back on a new connection")
            return True
        self.count("error", "identity_in_use", f"a second connection claims receiver {name!r}, which is live: "
                                               f"refused", receiver=name)
        return False

    def handle(self, frames: Parts, user_id: "str | None" = None) -> None:
        """One message from a receiver (ROUTER frames: routing id first); ``user_id``
        its connection's ZAP user id (CURVE)."""
        if len(frames) < 2:
            self.count("error", "bad_parts", "delivery message without a routing id")
            return
        route = bytes(frames[0])
        try:
            message = unpack_delivery(frames[1:])
        except WireError as exc:
            self.count("error", exc.reason, f"rejected delivery message: {exc}")
            return
        if message.kind not in ("hello", "ack"):
            self.count("error", "bad_kind", f"a receiver sent {message.kind}")
            return
        name = self._identity(route, message, user_id)
        if name is None or not self._admit(name, route, proved=self.names is not None):
            return
        same_epoch = message.epoch == self.spool.epoch and message.seq != NO_SEQ
        ahead = same_epoch and self._claims_unsent(name, message)
        if ahead and message.kind != "hello":
            return
        delivered = message.seq if same_epoch and not ahead else None
        credit = max(1, min(message.extra & 0xFFFFFFFF, self.max_credit))
        max_bytes = (message.extra >> 32) << 10
        peer = self.peers.get(name)
        now = self.clock()
        if message.kind == "hello" or peer is None or peer.route != route:
            self._restart(name, Peer(route, -1, -1, credit, max_bytes, now, start=True, below=ahead), delivered)
        else:
            peer.credit, peer.max_bytes, peer.heard_s = credit, max_bytes, now
            if delivered is not None and delivered > peer.acked:
                peer.acked = delivered
                peer.next_seq = max(peer.next_seq, delivered + 1)
        if delivered is not None:
            self.spool.acknowledge(name, delivered)

    def _restart(self, name, peer, delivered):
        """Take ``peer`` as receiver ``name``'s, its stream restarted after
        ``delivered``; one whose claim was refused (``peer.below``) is started where
        the spool opened, with a start that says so."""
        start = self.spool.opened_seq if peer.below else self._start_for(name, delivered)
        self.started[name] = True
        if len(self.started) > STARTED_NAMES:
            self.started.popitem(last=False)
        known = self.peers.get(name)
        if known is not None and start < known.next_seq:
            self.resent += known.next_seq - start         # sent once already: a receiver that came back
        peer.acked, peer.next_seq = start - 1, start
        self.peers[name] = peer

    def _claims_unsent(self, name, message):
        """Whether a hello or ack of this spool's epoch names a seq the spool never
        issued, or one it issued since it opened but never sent this receiver (counted
        ``bad_seq``).  Believed, the first told every receiver that those seqs were
        lost, pinned nothing real, or overflowed; the second is a spool restored from an
        older copy, reissuing seqs the receiver had (it took them for duplicates)."""
        spool = self.spool
        if message.seq < spool.next_seq and (message.seq < spool.opened_seq or name in self.started):
            return False
        self.count("error", "bad_seq", f"receiver {name!r} claims seq {message.seq}, which this spool did not send "
                                       f"it since it opened at seq {spool.opened_seq} (it has issued "
                                       f"{spool.next_seq}): a spool restored from an older copy, or a forged "
                                       f"{message.kind}", receiver=name)
        return True

    def _start_for(self, name, delivered):
        """The first seq a receiver needs: after what it says it has, or what the spool
        knows it acknowledged, or (a receiver never seen) the oldest stored."""
        if delivered is not None:
            return delivered + 1
        if name in self.spool.acks:
            return self.spool.acks[name] + 1
        first = self.spool.next_stored(0)
        return self.spool.durable_seq if first is None else first

    def expire(self) -> "list[str]":
        """Forget receivers silent for ``ttl_s`` (declared ones stay): the spool no
        longer keeps records for them.  Return their names.  While the spool is full,
        silence costs an undeclared receiver its place after ``live_s`` already (a
        receiver that is there says hello or acks every second): a ghost that said
        hello once held every receiver's records back for the whole ttl."""
        now = self.clock()
        ttl_s = self.live_s if self.spool.full() else self.ttl_s
        gone = [name for name, peer in self.peers.items()
                if now - peer.heard_s > ttl_s and name not in self.declared]
        # A receiver in acks.json from before a restart has no peer: it has a ttl from the open.
        gone += [name for name in self.spool.acks if name not in self.peers and name not in self.declared
                 and now - self._opened_s > ttl_s]
        for name in gone:
            self.peers.pop(name, None)
            self.spool.forget(name)
        return gone

    # ------------------------------------------------------------------ sending
    def _window(self, peer):
        """Records a receiver may have in flight: its credit, within its share of the total."""
        return max(1, min(peer.credit, self.max_unacked // max(1, len(self.peers))))

    def _limit(self, peer):
        limits = [b for b in (peer.max_bytes, self.max_record_bytes) if b]
        return min(limits) if limits else None

    def _send(self, peer, frames, copy=True):
        """Send to a receiver without blocking; False when its connection is gone
        (EHOSTUNREACH, with ROUTER_MANDATORY) or its queue is full (EAGAIN)."""
        import zmq
        try:
            self.socket.send_multipart([peer.route] + frames, zmq.NOBLOCK, copy=copy)
            return True
        except zmq.ZMQError as exc:
            if exc.errno == errno.EHOSTUNREACH:
                peer.gone = True
            elif exc.errno != errno.EAGAIN:
                raise
            return False

    def _start(self, peer):
        limit = min(self.max_record_bytes, START_BELOW - 1)
        return pack_delivery("start", self.spool.epoch, peer.next_seq, limit | (START_BELOW if peer.below else 0))

    def _gap(self, name, peer, first, last, reason, why):
        """Tell a receiver that ``first .. last`` will not come; False if it could not be told."""
        if not self._send(peer, pack_delivery("gap", self.spool.epoch, first, last, reason=reason)):
            return False
        self.count("drop", reason, why, receiver=name)
        peer.next_seq = last + 1
        return True

    def pump(self, budget: int = 256) -> int:
        """Send what each receiver's credit allows (at most ``budget`` messages).  A
        receiver whose connection has gone is dropped from the peers (the spool keeps
        its position until it comes back or expires)."""
        from .spool import SpoolError
        sent = 0
        for name, peer in list(self.peers.items()):
            try:
                sent += self._pump_one(name, peer, budget - sent)
            except SpoolError as exc:            # a record not read now (no descriptor left): the next pump tries
                self.count("error", "spool_failed", str(exc))
                break
            if peer.gone:
                del self.peers[name]
        return sent

    def _pump_one(self, name, peer, budget):
        sent = 0
        if peer.start:
            peer.start = not self._send(peer, self._start(peer))
        window, limit = self._window(peer), self._limit(peer)
        while (not peer.gone and sent < budget and peer.next_seq < self.spool.durable_seq
               and peer.next_seq - peer.acked - 1 < window):
            seq = peer.next_seq
            body = self.spool.read(seq)
            if body is None:
                following = self.spool.next_stored(seq)
                last = (following if following is not None else self.spool.durable_seq) - 1
                done = self._gap(name, peer, seq, last, "spool_gap", f"seqs {seq}..{last} are not in the spool: "
                                                                     f"sent as a gap")
            else:
                parts = unpack_parts(body)
                if limit is not None and len(parts[-1]) > limit:
                    done = self._gap(name, peer, seq, seq, "too_large", f"record {seq} of {len(parts[-1])} bytes "
                                                                        f"is over receiver {name!r}'s limit of {limit}")
                else:
                    done = self._send(peer, pack_delivery("rec", self.spool.epoch, seq, 0, parts), copy=False)
                    peer.next_seq += done
            if not done:
                break                           # gone, or its queue full: the next pump tries again
            sent += 1
        return sent


class ReliableReceiver:
    """The receiver's side: a DEALER socket, its positions and its credit.

    Two positions: ``delivered``, the last seq handed to the daemon (what ordering
    and duplicates are judged by), and ``done``, the last one the daemon has made
    durable (:meth:`completed`), which is all a hello or an ack ever names: records
    in the daemon's hands but not yet stored stay in the encoder's spool."""

    def __init__(self, socket: "zmq.Socket[bytes]", epoch: "int | None" = None, delivered: "int | None" = None,
                 credit: int = 64, hello_s: float = 1.0, name: "str | None" = None, max_bytes: int = 0) -> None:
        self.socket = socket
        self.name = name                        # what it claims to be (CURVE: its key decides)
        self.max_bytes = max_bytes              # the largest record it takes, advertised
        self.epoch = epoch                      # the spool it has a position in (None: none yet)
        self.delivered = -1 if delivered is None else delivered     # last seq delivered there
        self.done_epoch, self.done = epoch, self.delivered          # the durable position
        self.credit = credit
        self.hello_s = hello_s
        self.heard_s = 0.0
        self.counts = {"duplicates": 0, "out_of_order": 0, "gap_seqs": 0, "hellos": 0, "unsent": 0}

    def _send(self, kind):
        """A hello or an ack, never blocking: a DEALER with no connection (its CURVE key
        refused, the encoder down) would wait for one for ever, and this receiver with it
        (a refused receiver hung so before READY, under load).  One not sent is no loss: both name the
        position cumulatively, and a hello goes again after ``hello_s`` of silence."""
        import zmq
        durable = self.epoch is not None and self.done_epoch == self.epoch and self.done >= 0
        seq = self.done if durable else NO_SEQ
        extra = self.credit | (min(self.max_bytes >> 10, 0xFFFFFFFF) << 32)
        try:
            self.socket.send_multipart(pack_delivery(kind, self.epoch or 0, seq, extra,
                                                     name=self.name if kind == "hello" else None), zmq.NOBLOCK)
        except zmq.Again:
            self.counts["unsent"] += 1

    def hello(self) -> None:
        self._send("hello")
        self.counts["hellos"] += 1
        self.heard_s = time.monotonic()

    def ack(self) -> None:
        self._send("ack")

    def completed(self, epoch: "int | None", seq: int) -> None:
        """The daemon has stored everything through ``seq`` of ``epoch``: the position
        its acks and hellos name from now on."""
        self.done_epoch, self.done = epoch, seq

    def tick(self, busy: bool = False) -> None:
        """Say hello again after ``hello_s`` of silence (the encoder may have restarted),
        unless the daemon is ``busy`` with records it has (then the encoder is waiting
        for its acks, which are on their way)."""
        if not busy and time.monotonic() - self.heard_s > self.hello_s:
            self.hello()

    def handle(self, frames: Parts) -> "tuple[str, Any] | None":
        """One message from the encoder: (kind, parts) to act on, or None.

        kind "rec": deliver ``parts`` (a record message) and then call :meth:`ack`;
        kind "gap": ``parts`` is (first, last, reason), seqs it will never get;
        kind "epoch": ``parts`` is (old epoch, last seq delivered there): the spool it
        had a position in is gone, and what it had not yet delivered with it;
        kind "rollback": ``parts`` is (first seq, its position): the encoder's spool
        never issued its position, so it was restored from an older copy; the seqs
        from ``first`` on are new records (delivered, not taken for duplicates)."""
        self.heard_s = time.monotonic()
        message = unpack_delivery(frames)          # WireError goes to the caller's counters
        if message.kind not in ("start", "rec", "gap"):
            raise WireError("bad_kind", f"the encoder sent {message.kind}")
        if message.kind == "start":
            if message.epoch != self.epoch or self.delivered < 0:
                lost = (self.epoch, self.delivered) if self.epoch is not None and message.epoch != self.epoch else None
                self.epoch, self.delivered = message.epoch, message.seq - 1
                if lost is not None:
                    return "epoch", lost
            elif message.extra & START_BELOW:
                rolled_back = (message.seq, self.done)
                self.delivered = message.seq - 1
                return "rollback", rolled_back
            return None
        expected = self.delivered + 1
        last = message.extra if message.kind == "gap" else message.seq
        if message.epoch == self.epoch and last < expected:
            self.counts["duplicates"] += 1
            self.ack()
            return None
        if message.epoch != self.epoch or message.seq != expected:
            self.counts["out_of_order"] += 1        # something was lost in transit: start again from here
            self.hello()
            return None
        self.delivered = last
        if message.kind == "gap":
            self.counts["gap_seqs"] += last - message.seq + 1
            self.ack()
            return "gap", (message.seq, last, message.reason)
        return "rec", message.parts


def describe_event(kind: str, body: "tuple[Any, ...]", endpoint: str) -> "tuple[int, str, dict[str, Any], str]":
    """(log level, message, log fields, the frames.jsonl error) of what
    :meth:`ReliableReceiver.handle` returned as ``gap``, ``epoch`` or ``rollback`` for
    ``endpoint``."""
    if kind == "gap":
        first, last, reason = body
        why = "over this receiver's --max-message-mb" if reason == "too_large" else "lost by the encoder's spool"
        return (logging.WARNING, f"spool seqs {first}..{last} will not come: {why}",
                {"first": first, "last": last, "reason": reason or "spool_gap"},
                f"gap: spool seqs {first}..{last} {why}")
    if kind == "rollback":
        first, last = body
        return (logging.ERROR, f"the encoder at {endpoint} started this receiver at spool seq {first}, below "
                f"{last + 1}: its spool was restored from an older copy; seqs {first}..{last} are new records now, "
                f"and what the lost copy held after seq {first - 1} that this receiver had not got is lost",
                {"first": first, "last": last, "reason": "spool_rollback"},
                f"rollback: the encoder's spool was restored from an older copy at seq {first}")
    old_epoch, old_seq = body
    return (logging.ERROR, f"the encoder at {endpoint} has a new spool: records after seq {old_seq} of its old "
            f"spool {old_epoch:016x} that were not delivered are lost",
            {"old_epoch": f"{old_epoch:016x}", "last_seq": old_seq},
            f"epoch: the encoder's spool {old_epoch:016x} is gone; records after seq {old_seq} not delivered are lost")
