"""Transports of the SITL: ``udpin`` (server, many peers), ``udpout`` (client), ``tcpin`` (server, many clients).

A link moves bytes only. Each remote peer gets its own pymavlink parser (made
by the ``make_parser`` callable) so that interleaved streams from several
ground stations do not corrupt each other's framing.
"""

from __future__ import annotations

import socket
import sys
import time

MAX_PEERS = 16
PEER_IDLE_S = 5.0  # s (wall, monotonic): a UDP peer silent this long may give up its slot
MAX_DATAGRAMS_PER_POLL = 256
TCP_CHUNK = 65536


LOOPBACK_HOSTS = ("127.0.0.1", "localhost")


def parse_url(url: str, allow_remote: bool = False) -> tuple[str, str, int]:
    """``udpin:HOST:PORT`` -> ``("udpin", HOST, PORT)``; ValueError on bad input.

    Servers (``udpin``, ``tcpin``) bind to loopback only unless ``allow_remote``.
    """
    parts = url.split(":")
    if len(parts) != 3 or parts[0] not in ("udpin", "udpout", "tcpin"):
        raise ValueError(f"--link must be udpin:HOST:PORT, udpout:HOST:PORT or tcpin:HOST:PORT, got {url!r}")
    kind, host, port_text = parts
    try:
        port = int(port_text)
    except ValueError:
        raise ValueError(f"--link port must be an integer, got {port_text!r} in {url!r}") from None
    if not 0 <= port <= 65535:
        raise ValueError(f"--link port must be 0..65535, got {port} in {url!r}")
    if kind == "udpout" and port == 0:
        raise ValueError(f"--link udpout needs a real port, got 0 in {url!r}")
    if not host:
        raise ValueError(f"--link host is empty in {url!r}")
    if kind != "udpout" and host not in LOOPBACK_HOSTS and not allow_remote:
        raise ValueError(f"--link {url}: binding to a non-loopback address needs --allow-remote")
    return kind, host, port


def _datagrams(sock):
    """Yield ``(data, addr)`` for the datagrams waiting on the non-blocking ``sock``.

    At most MAX_DATAGRAMS_PER_POLL reads per call, so that a flood cannot starve the
    control loop. A refused or reset read (ICMP port unreachable from a gone peer, or
    nobody listening at a udpout target yet) is skipped.
    """
    for _ in range(MAX_DATAGRAMS_PER_POLL):
        try:
            datagram = sock.recvfrom(65536)
        except BlockingIOError:
            return
        except (ConnectionRefusedError, ConnectionResetError):
            continue
        yield datagram


class _Peer:
    def __init__(self, parser, address):
        self.parser = parser
        self.address = address
        self.last_heard = time.monotonic()


class UdpIn:
    """UDP server: replies to every address it has heard from (up to MAX_PEERS; a newcomer
    replaces only a peer silent for PEER_IDLE_S)."""

    def __init__(self, host: str, port: int, make_parser):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((host, port))
        self.sock.setblocking(False)
        self.make_parser = make_parser
        self.peers: dict = {}
        self.url = f"udpin:{host}:{self.sock.getsockname()[1]}"

    def filenos(self):
        return [self.sock.fileno()]

    def poll(self, ready):
        """Yield ``(peer, data)`` for the datagrams waiting (bounded per call)."""
        if self.sock.fileno() not in ready:
            return
        for data, addr in _datagrams(self.sock):
            peer = self.peers.get(addr)
            if peer is None:
                if len(self.peers) >= MAX_PEERS and not self._evict_idle_peer():
                    continue  # all slots busy with live peers: a flood of newcomers must not cut them off
                peer = self.peers[addr] = _Peer(self.make_parser(), addr)
            peer.last_heard = time.monotonic()
            yield peer, data

    def _evict_idle_peer(self) -> bool:
        """Drop the longest-silent peer if it has been silent for PEER_IDLE_S; True if one was dropped."""
        addr, peer = min(self.peers.items(), key=lambda item: item[1].last_heard)
        if time.monotonic() - peer.last_heard < PEER_IDLE_S:
            return False
        del self.peers[addr]
        return True

    def send(self, data: bytes):
        for addr in list(self.peers):
            try:
                self.sock.sendto(data, addr)
            except (BlockingIOError, ConnectionRefusedError):
                pass  # UDP is lossy by contract: a full buffer or a gone peer drops this datagram

    def close(self):
        self.sock.close()


class UdpOut:
    """UDP client: sends to a fixed address, listens on an ephemeral port of the same host."""

    def __init__(self, host: str, port: int, make_parser):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((host if host in LOOPBACK_HOSTS else "", 0))
        self.sock.setblocking(False)
        self.target = (host, port)
        self.peer = _Peer(make_parser(), self.target)
        self.url = f"udpout:{host}:{port}"

    def filenos(self):
        return [self.sock.fileno()]

    def poll(self, ready):
        if self.sock.fileno() not in ready:
            return
        for data, _addr in _datagrams(self.sock):
            yield self.peer, data

    def send(self, data: bytes):
        try:
            self.sock.sendto(data, self.target)
        except (BlockingIOError, ConnectionRefusedError):
            pass  # lossy by contract, see UdpIn.send

    def close(self):
        self.sock.close()


class TcpIn:
    """TCP server: any number of clients (up to MAX_PEERS); a client too slow to read loses telemetry."""

    def __init__(self, host: str, port: int, make_parser):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.sock.bind((host, port))
        self.sock.listen(8)
        self.sock.setblocking(False)
        self.make_parser = make_parser
        self.clients: dict = {}  # fileno -> (socket, peer)
        self.dropped_bytes = 0
        self.url = f"tcpin:{host}:{self.sock.getsockname()[1]}"

    def filenos(self):
        return [self.sock.fileno(), *self.clients]

    def _drop(self, fd):
        conn, _peer = self.clients.pop(fd)
        conn.close()

    def poll(self, ready):
        if self.sock.fileno() in ready:
            for _ in range(MAX_PEERS):
                try:
                    conn, addr = self.sock.accept()
                except BlockingIOError:
                    break
                if len(self.clients) >= MAX_PEERS:
                    conn.close()
                    continue
                conn.setblocking(False)
                conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                self.clients[conn.fileno()] = (conn, _Peer(self.make_parser(), addr))
        for fd in [fd for fd in self.clients if fd in ready]:
            conn, peer = self.clients[fd]
            try:
                data = conn.recv(TCP_CHUNK)
            except BlockingIOError:
                continue
            except OSError:
                self._drop(fd)
                continue
            if not data:
                self._drop(fd)
                continue
            yield peer, data

    def send(self, data: bytes):
        for fd in list(self.clients):
            conn, _peer = self.clients[fd]
            try:
                sent = conn.send(data)
            except BlockingIOError:
                sent = 0
            except OSError:
                self._drop(fd)
                continue
            if sent < len(data):
                # A partial frame would desynchronise the client: drop the client instead.
                self.dropped_bytes += len(data) - sent
                if sent:
                    self._drop(fd)
                    sys.stderr.write("sitl: dropped a TCP client that stopped reading\n")

    def close(self):
        for fd in list(self.clients):
            self._drop(fd)
        self.sock.close()


def open_link(url: str, make_parser, allow_remote: bool = False):
    """Open the link named by ``url`` (see :func:`parse_url`)."""
    kind, host, port = parse_url(url, allow_remote)
    cls = {"udpin": UdpIn, "udpout": UdpOut, "tcpin": TcpIn}[kind]
    try:
        return cls(host, port, make_parser)
    except OSError as exc:
        raise OSError(f"cannot open {url}: {exc.strerror or exc}") from None
