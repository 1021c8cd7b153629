"""Reliable delivery over ROUTER/DEALER: the encoder's sender, the receiver's side.

The encoder binds a ROUTER; each receiver connects a DEALER with a fixed routing id
(its name), so a receiver that restarts is the same peer.  The protocol
(envelope layout in :mod:`.wire`)::

    receiver                                  encoder (spool: epoch, seqs 0, 1, ...)
       hello (last delivered, credit)  --->   resend from there
                                       <---   start (epoch, first seq), when the
                                              receiver has no position in this epoch
                                       <---   rec (epoch, seq, record) ... at most
                                              `credit` beyond the last ack
                                       <---   gap (first, last): seqs the spool lost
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
  transit (it says hello to be resent from its position).  Its position survives a restart when the caller persists it
  (the receiver daemon keeps it in the frames.jsonl delivery log).
"""

import time
from dataclasses import dataclass

from .wire import NO_SEQ, WireError, pack_delivery, unpack_delivery, unpack_parts

__all__ = ["ReliableSender", "ReliableReceiver", "Peer"]


@dataclass
class Peer:
    acked: int                 # last seq acknowledged (-1: none)
    next_seq: int              # next seq to send
    credit: int
    start: bool = False        # a start message is due before the next record


#: How far past the spool's next seq a receiver may say it has been (16.7 M records,
#: six days at 30 fps): a spool that lost its tail is believed up to this.
MAX_SEQ_AHEAD = 1 << 24


class ReliableSender:
    """The encoder's side: a ROUTER socket and the spool."""

    def __init__(self, socket, spool, count=lambda kind, reason, message=None, **fields: None, max_credit=1024):
        self.socket = socket
        self.spool = spool
        self.count = count
        self.max_credit = max_credit
        self.peers = {}
        self.resent = 0               # records sent again after a hello moved a receiver back

    def _start_for(self, receiver, delivered):
        """The first seq a receiver needs: after what it says it has, or what the spool
        knows it acknowledged, or (a receiver never seen) the oldest stored."""
        if delivered is not None:
            return delivered + 1
        if receiver in self.spool.acks:
            return self.spool.acks[receiver] + 1
        first = self.spool.next_stored(0)
        return self.spool.durable_seq if first is None else first

    def handle(self, frames):
        """One message from a receiver (ROUTER frames: identity first)."""
        if len(frames) < 2:
            self.count("error", "bad_parts", "delivery message without a routing id")
            return
        identity = bytes(frames[0])
        receiver = identity.decode("ascii", "replace")
        try:
            message = unpack_delivery(frames[1:])
        except WireError as exc:
            self.count("error", exc.reason, f"rejected delivery message from {receiver!r}: {exc}")
            return
        if message.kind not in ("hello", "ack"):
            self.count("error", "bad_kind", f"receiver {receiver!r} sent {message.kind}")
            return
        same_epoch = message.epoch == self.spool.epoch and message.seq != NO_SEQ
        if same_epoch and message.seq >= self.spool.next_seq + MAX_SEQ_AHEAD:
            # More than a spool could have lost: a hostile or broken peer.  Believing it
            # would tell every other receiver that those seqs were lost (or overflow).
            self.count("error", "bad_seq", f"receiver {receiver!r} claims seq {message.seq}, "
                                           f"{message.seq - self.spool.next_seq} past the spool's next")
            return
        delivered = message.seq if same_epoch else None
        credit = max(1, min(message.extra, self.max_credit))
        if same_epoch and delivered >= self.spool.next_seq:
            self.spool.skip_to(delivered + 1)     # the receiver saw seqs this spool lost: never reuse them
        peer = self.peers.get(identity)
        if message.kind == "hello" or peer is None:
            start = self._start_for(receiver, delivered)
            if peer is not None and start < peer.next_seq:
                self.resent += peer.next_seq - start      # sent once already: a receiver that came back
            self.peers[identity] = Peer(start - 1, start, credit, start=delivered is None)
        else:
            peer.credit = credit
            if delivered is not None and delivered > peer.acked:
                peer.acked = delivered
                peer.next_seq = max(peer.next_seq, delivered + 1)
        if delivered is not None:
            self.spool.acknowledge(receiver, delivered)

    def pump(self, budget=256):
        """Send what each receiver's credit allows (at most ``budget`` messages)."""
        sent = 0
        for identity, peer in self.peers.items():
            if peer.start:
                self.socket.send_multipart([identity] + pack_delivery("start", self.spool.epoch, peer.next_seq))
                peer.start = False
            while sent < budget and peer.next_seq < self.spool.durable_seq and (
                    peer.next_seq - peer.acked - 1 < peer.credit):
                seq = peer.next_seq
                body = self.spool.read(seq)
                if body is None:
                    following = self.spool.next_stored(seq)
                    last = (following if following is not None else self.spool.durable_seq) - 1
                    self.socket.send_multipart([identity] + pack_delivery("gap", self.spool.epoch, seq, last))
                    self.count("drop", "spool_gap", f"seqs {seq}..{last} are not in the spool: sent as a gap",
                               receiver=identity.decode("ascii", "replace"))
                    peer.next_seq = last + 1
                else:
                    parts = unpack_parts(body)
                    self.socket.send_multipart([identity] + pack_delivery("rec", self.spool.epoch, seq, 0, parts),
                                               copy=False)
                    peer.next_seq = seq + 1
                sent += 1
        return sent


class ReliableReceiver:
    """The receiver's side: a DEALER socket, its position and its credit."""

    def __init__(self, socket, epoch=None, delivered=None, credit=64, hello_s=1.0):
        self.socket = socket
        self.epoch = epoch                      # the spool it has a position in (None: none yet)
        self.delivered = -1 if delivered is None else delivered     # last seq delivered there
        self.credit = credit
        self.hello_s = hello_s
        self.heard_s = 0.0
        self.counts = {"duplicates": 0, "out_of_order": 0, "gap_seqs": 0, "hellos": 0}

    def _send(self, kind):
        seq = NO_SEQ if self.epoch is None or self.delivered < 0 else self.delivered
        self.socket.send_multipart(pack_delivery(kind, self.epoch or 0, seq, self.credit))

    def hello(self):
        self._send("hello")
        self.counts["hellos"] += 1
        self.heard_s = time.monotonic()

    def ack(self):
        self._send("ack")

    def tick(self):
        """Say hello again after ``hello_s`` of silence (the encoder may have restarted)."""
        if time.monotonic() - self.heard_s > self.hello_s:
            self.hello()

    def handle(self, frames):
        """One message from the encoder: (kind, parts) to act on, or None.

        kind "rec": deliver ``parts`` (a record message) and then call :meth:`ack`;
        kind "gap": ``parts`` is (first, last), seqs the encoder lost for good."""
        self.heard_s = time.monotonic()
        message = unpack_delivery(frames)          # WireError goes to the caller's counters
        if message.kind not in ("start", "rec", "gap"):
            raise WireError("bad_kind", f"the encoder sent {message.kind}")
        if message.kind == "start":
            if message.epoch != self.epoch or self.delivered < 0:
                self.epoch, self.delivered = message.epoch, message.seq - 1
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
            return "gap", (message.seq, last)
        return "rec", message.parts
