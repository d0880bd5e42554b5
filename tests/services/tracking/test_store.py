"""Connecting to a store: a server that asks for credentials is told apart from one that is down."""

from __future__ import annotations

import http.server
import threading

import pytest

from services.runtime.errors import RuntimeFailure
from services.tracking import store


class _AuthRequired(http.server.BaseHTTPRequestHandler):
    """What MLflow's basic-auth app answers a request without valid credentials. The app
    itself needs the `mlflow[auth]` extra, which the test environment does not install."""

    def do_GET(self):  # noqa: N802
        self._refuse()

    def do_POST(self):  # noqa: N802
        self._refuse()

    def _refuse(self):
        body = b"You are not authenticated. Please see the documentation on how to authenticate."
        self.send_response(401)
        self.send_header("WWW-Authenticate", 'Basic realm="mlflow"')
        self.send_header("Content-Length", str(len(body)))
        self.end_headers()
        self.wfile.write(body)

    def log_message(self, *args):
        pass


@pytest.fixture
def auth_server():
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), _AuthRequired)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    yield f"http://127.0.0.1:{server.server_address[1]}"
    server.shutdown()


def test_a_server_that_wants_credentials_says_so_in_one_line(auth_server, monkeypatch):
    monkeypatch.delenv("MLFLOW_TRACKING_USERNAME", raising=False)
    monkeypatch.delenv("MLFLOW_TRACKING_PASSWORD", raising=False)
    with pytest.raises(RuntimeFailure) as e:
        store.connect(auth_server)
    message = str(e.value)
    assert "\n" not in message and "unreachable" not in message
    assert "refused a request without credentials (HTTP 401)" in message and "MLFLOW_TRACKING_USERNAME" in message


def test_wrong_credentials_are_named_as_the_ones_refused(auth_server, monkeypatch):
    monkeypatch.setenv("MLFLOW_TRACKING_USERNAME", "someone")
    monkeypatch.setenv("MLFLOW_TRACKING_PASSWORD", "wrong")
    with pytest.raises(RuntimeFailure, match=r"refused the credentials in MLFLOW_TRACKING_USERNAME/PASSWORD \(HTTP 401\)"):
        store.connect(auth_server)
