"""Raw HTTP and WebSocket-handshake requests for the web server tests: nothing normalised on the client
side, so a ``..`` or an odd header reaches the server exactly as an attacker would send it."""
from __future__ import annotations

import base64
import http.client
import json
import os
import socket


def port_of(srv) -> int:
    """The port of a server given as a number, a dict with "port" or anything with ``.port``."""
    return srv if isinstance(srv, int) else srv["port"] if isinstance(srv, dict) else srv.port


def raw(srv, method, path, body=None, headers=None):
    """(status, headers, body bytes) of one request to ``srv`` (see :func:`port_of`) on 127.0.0.1,
    its path and headers sent exactly as given (``Host`` defaults to the server's own); ``body``
    bytes/str are sent with a Content-Length, an iterator of bytes chunked."""
    conn = http.client.HTTPConnection("127.0.0.1", port_of(srv), timeout=10)
    try:
        h = {"Host": f"127.0.0.1:{port_of(srv)}"}
        if body is not None and not isinstance(body, (bytes, str)) and not hasattr(body, "__iter__"):
            body = json.dumps(body)
        h.update(headers or {})
        conn.putrequest(method, path, skip_host=True, skip_accept_encoding=True)
        for k, v in h.items():
            conn.putheader(k, v)
        if isinstance(body, (bytes, str)):
            data = body.encode() if isinstance(body, str) else body
            if "Content-Length" not in h and "Transfer-Encoding" not in h:
                conn.putheader("Content-Length", str(len(data)))
            conn.endheaders(data)
        elif body is not None:            # an iterator of chunks: chunked transfer encoding
            conn.putheader("Transfer-Encoding", "chunked")
            conn.endheaders()
            try:
                for chunk in body:
                    conn.send(b"%x\r\n%s\r\n" % (len(chunk), chunk))
                conn.send(b"0\r\n\r\n")
            except BrokenPipeError:
                # a server refusing the body (413) may answer and close before all of it is sent
                # (RFC 9110 §15.5.14); its answer is already in this socket's receive buffer
                pass
        else:
            conn.endheaders()
        res = conn.getresponse()
        return res.status, res.headers, res.read()
    finally:
        conn.close()


def ws_handshake(srv, path="/ws", headers=None):
    """(status line, body) of a raw WebSocket upgrade request to ``srv`` (see :func:`port_of`)."""

    key = base64.b64encode(os.urandom(16)).decode()
    h = {"Host": f"127.0.0.1:{port_of(srv)}", "Upgrade": "websocket", "Connection": "Upgrade",
         "Sec-WebSocket-Key": key, "Sec-WebSocket-Version": "13", **(headers or {})}
    with socket.create_connection(("127.0.0.1", port_of(srv)), timeout=10) as s:
        s.sendall((f"GET {path} HTTP/1.1\r\n" + "".join(f"{k}: {v}\r\n" for k, v in h.items()) + "\r\n").encode())
        data = b""
        while b"\r\n\r\n" not in data:
            chunk = s.recv(4096)
            if not chunk:
                break
            data += chunk
        head, _, rest = data.partition(b"\r\n\r\n")
        status = head.split(b"\r\n")[0].decode()
        length = next((int(line.split(b":")[1]) for line in head.split(b"\r\n") if line.lower().startswith(b"content-length")), 0)
        while len(rest) < length:
            chunk = s.recv(4096)
            if not chunk:
                break
            rest += chunk
    return status, rest[:length] if length else rest
