"""Finding dataset files (search order, messages) and downloading (resume, atomic, sha256)."""

import dataclasses
import hashlib
import http.server
import json
import socket
import threading
import time

import numpy as np
import pytest

from cabi_core.datasets import DatasetNotFoundError, load_dataset
from cabi_core.datasets.errors import DownloadError
from cabi_core.datasets.locate import download_file, locate
from cabi_core.datasets.registry import get_spec
from tests.data_helpers import mujoco_v0_arrays, write_h5


@pytest.fixture
def clean_env(tmp_path, monkeypatch):
    for var in ("CABI_DATASET_DIR", "D4RL_DATASET_DIR", "MINARI_DATASETS_PATH", "CABI_REBUILT_DIR"):
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    monkeypatch.setenv("CABI_DOWNLOAD", "0")
    return tmp_path


def _put(d, name="hopper_medium.hdf5"):
    return write_h5(d / name, mujoco_v0_arrays())


def test_search_order(clean_env, monkeypatch):
    t = clean_env
    spec = get_spec("hopper-medium")
    home_d4rl = _put(t / "home" / ".d4rl" / "datasets")
    assert locate(spec).path == home_d4rl
    rebuilt = _put(t / "rebuilt", "hopper-medium.hdf5")
    monkeypatch.setenv("CABI_REBUILT_DIR", str(t / "rebuilt"))
    assert locate(spec).path == home_d4rl  # the D4RL cache beats a rebuilt copy
    d4rl_env = _put(t / "d4rl_env")
    monkeypatch.setenv("D4RL_DATASET_DIR", str(t / "d4rl_env"))
    assert locate(spec).how == "$D4RL_DATASET_DIR" and locate(spec).path == d4rl_env
    cabi_env = _put(t / "cabi_env", "hopper-medium-v0.hdf5")  # named by D4RL id
    monkeypatch.setenv("CABI_DATASET_DIR", str(t / "cabi_env"))
    assert locate(spec).path == cabi_env
    explicit_dir = _put(t / "dir", "hopper-medium.hdf5")  # named by paper name
    assert locate(spec, dataset_dir=t / "dir").path == explicit_dir
    assert locate(spec, file=rebuilt, dataset_dir=t / "dir").path == rebuilt


def test_rebuilt_copy_found(clean_env, monkeypatch):
    monkeypatch.setenv("CABI_REBUILT_DIR", str(clean_env / "rb"))
    p = _put(clean_env / "rb", "hopper-medium.hdf5")
    assert locate(get_spec("hopper-medium")).path == p


def test_not_found_message(clean_env):
    with pytest.raises(DatasetNotFoundError) as exc:
        load_dataset("hopper-medium", dataset_dir=clean_env / "nowhere")
    msg = str(exc.value)
    assert "hopper-medium" in msg and "Tried:" in msg
    assert str(clean_env / "nowhere" / "hopper_medium.hdf5") in msg
    assert ".d4rl/datasets" in msg and "download: disabled" in msg
    assert "python -m flows.rebuild --task hopper-medium" in msg
    assert exc.value.tried


def test_not_found_human_says_cannot_rebuild(clean_env):
    with pytest.raises(DatasetNotFoundError) as exc:
        load_dataset("pen-human")
    assert "cannot be rebuilt" in str(exc.value) and "minari download D4RL/pen/human-v2" in str(exc.value)


def test_explicit_missing_file(clean_env):
    with pytest.raises(DatasetNotFoundError, match="does not exist"):
        load_dataset("hopper-medium", file=clean_env / "nope.hdf5")


# ---- a local HTTP server ---------------------------------------------------------------------

PAYLOAD = np.random.default_rng(0).bytes(300_000)
SHA = hashlib.sha256(PAYLOAD).hexdigest()


class _Handler(http.server.BaseHTTPRequestHandler):
    protocol_version = "HTTP/1.1"

    def log_message(self, *args):  # quiet
        pass

    def do_GET(self):
        srv = self.server
        srv.requests.append(self.headers.get("Range"))
        data = srv.payload
        start = 0
        rng = self.headers.get("Range")
        if rng and srv.honour_range:
            start = int(rng.split("=")[1].split("-")[0])
            if start >= len(data):
                self.send_response(416)
                self.send_header("Content-Length", "0")
                self.end_headers()
                return
            self.send_response(206)
            self.send_header("Content-Range", f"bytes {start}-{len(data) - 1}/{len(data)}")
        else:
            self.send_response(200)
        body = data[start:]
        self.send_header("Content-Length", str(len(body)))
        self.end_headers()
        if srv.cut_first and len(srv.requests) == 1:
            self.wfile.write(body[: len(body) // 2])  # then drop the connection mid-transfer
            self.wfile.flush()
            self.close_connection = True
            self.connection.shutdown(socket.SHUT_RDWR)
            return
        self.wfile.write(body)


@pytest.fixture
def server():
    srv = http.server.ThreadingHTTPServer(("127.0.0.1", 0), _Handler)
    srv.payload = PAYLOAD
    srv.requests = []
    srv.cut_first = False
    srv.honour_range = True
    th = threading.Thread(target=srv.serve_forever, daemon=True)
    th.start()
    try:
        yield srv
    finally:
        srv.shutdown()
        srv.server_close()
        th.join(5)


def _url(srv, name="hopper_medium.hdf5"):
    return f"http://127.0.0.1:{srv.server_address[1]}/{name}"


def test_download_complete(server, tmp_path):
    dest = download_file(_url(server), tmp_path / "x.hdf5", expected_sha256=SHA, progress=False)
    assert dest.read_bytes() == PAYLOAD
    side = json.loads((tmp_path / "x.hdf5.json").read_text())
    assert side["sha256"] == SHA and side["size"] == len(PAYLOAD)
    assert not (tmp_path / "x.hdf5.part").exists()


def test_download_resumes_after_cut_connection(server, tmp_path):
    server.cut_first = True
    dest = download_file(_url(server), tmp_path / "x.hdf5", expected_sha256=SHA, progress=True, backoff=0.01)
    assert dest.read_bytes() == PAYLOAD
    assert server.requests[0] is None
    assert server.requests[1] == f"bytes={len(PAYLOAD) // 2}-"  # resumed, not restarted


def test_download_resumes_existing_part_file(server, tmp_path):
    (tmp_path / "x.hdf5.part").write_bytes(PAYLOAD[:1000])
    download_file(_url(server), tmp_path / "x.hdf5", expected_sha256=SHA, progress=False)
    assert server.requests == ["bytes=1000-"]
    assert (tmp_path / "x.hdf5").read_bytes() == PAYLOAD


def test_download_server_ignoring_range_restarts(server, tmp_path):
    server.honour_range = False
    (tmp_path / "x.hdf5.part").write_bytes(b"garbage!" * 10)
    download_file(_url(server), tmp_path / "x.hdf5", expected_sha256=SHA, progress=False)
    assert (tmp_path / "x.hdf5").read_bytes() == PAYLOAD


def test_download_checksum_mismatch(server, tmp_path):
    with pytest.raises(DownloadError, match="sha256"):
        download_file(_url(server), tmp_path / "x.hdf5", expected_sha256="0" * 64, progress=False)
    assert not (tmp_path / "x.hdf5").exists()


def test_download_404(server, tmp_path, monkeypatch):
    server.payload = b""

    def handler_404(self):
        self.server.requests.append(None)
        self.send_error(404)

    monkeypatch.setattr(_Handler, "do_GET", handler_404)
    with pytest.raises(DownloadError, match="404"):
        download_file(_url(server), tmp_path / "x.hdf5", progress=False)


def test_download_offline_fails_fast(tmp_path):
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()  # nothing listens there now
    t0 = time.time()
    with pytest.raises(DownloadError):
        download_file(f"http://127.0.0.1:{port}/f.hdf5", tmp_path / "x.hdf5", progress=False, backoff=0.01)
    assert time.time() - t0 < 10


def test_load_dataset_downloads_into_cache(server, clean_env, monkeypatch):
    """End to end: nothing local → fetch from the (local) URL → read it."""
    h5 = write_h5(clean_env / "src" / "hopper_medium.hdf5", mujoco_v0_arrays())
    server.payload = h5.read_bytes()
    spec = dataclasses.replace(get_spec("hopper-medium"), url=_url(server))
    monkeypatch.setenv("D4RL_DATASET_DIR", str(clean_env / "cache"))
    hit = locate(spec, download=True, progress=False)
    assert hit.how == "download" and hit.path == clean_env / "cache" / "hopper_medium.hdf5"
    assert (clean_env / "cache" / "hopper_medium.hdf5.json").is_file()
    assert locate(spec, download=False).how == "$D4RL_DATASET_DIR"  # found locally next time
