"""A fake Hugging Face Hub served over real HTTP on 127.0.0.1, for tests.

``push_to_hub`` of ``datasets``, ``transformers``, ``peft`` (and anything else built on
``huggingface_hub``) runs its real code path against this server: repo creation, the
``preupload`` call, the Git LFS batch API and the LFS ``PUT`` upload, the ndjson ``commit``
call, plus the read side that those pushes need (repo info, tree listing, paths-info,
``resolve`` downloads with ``Range`` support, commits and refs listing).  So
``hf_hub_download``, ``from_pretrained`` and ``load_dataset`` of what was pushed work too.

Files live in memory, per repo and per commit.  Nothing here talks to the real Hub: while the
fixture is active a socket-level guard refuses every host name that is not local, and the
fixture fails the test at teardown if anything tried one.

Usage (the fixture is also registered in ``tests/conftest.py``)::

    from fake_hub import fake_hub  # noqa: F401  (pytest fixture)

    def test_push(fake_hub):
        Dataset.from_dict({"a": [1, 2]}).push_to_hub("user/ds")
        files = fake_hub.files("user/ds", repo_type="dataset")   # {path: bytes}
        assert ("POST", "/api/datasets/user/ds/commit/main") in fake_hub.requests

Outside pytest: ``with FakeHub() as hub, hub.activate(): ...``.
"""

from __future__ import annotations

import base64
import contextlib
import datetime as _dt
import fnmatch
import hashlib
import json
import os
import re
import socket
import socketserver
import sys
import tempfile
import threading
import traceback
import uuid
import warnings
from dataclasses import dataclass, field
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any, Iterator
from urllib.parse import parse_qs, unquote, urlsplit

import pytest

__all__ = ["FakeHub", "fake_hub"]

FAKE_TOKEN = "hf_fakehubtoken0123456789"

# Patterns of the .gitattributes the real Hub writes in a new repo: these paths are stored with LFS.
_LFS_PATTERNS = (
    "*.7z", "*.arrow", "*.bin", "*.bz2", "*.ckpt", "*.ftz", "*.gz", "*.h5", "*.joblib", "*.lfs.*",
    "*.mlmodel", "*.model", "*.msgpack", "*.npy", "*.npz", "*.onnx", "*.ot", "*.parquet", "*.pb",
    "*.pickle", "*.pkl", "*.pt", "*.pth", "*.rar", "*.safetensors", "*.tar", "*.tflite", "*.tgz",
    "*.wasm", "*.xz", "*.zip", "*.zst", "*tfevents*", "*.gguf",
)
_GITATTRIBUTES = "".join(f"{p} filter=lfs diff=lfs merge=lfs -text\n" for p in _LFS_PATTERNS).encode()
_TYPE_PREFIX = {"model": "", "dataset": "datasets/", "space": "spaces/", "kernel": "kernels/"}
_PLURAL_TO_TYPE = {"models": "model", "datasets": "dataset", "spaces": "space", "kernels": "kernel"}
# datasets builds its dataset-viewer URL as HF_ENDPOINT.replace("://", "://datasets-server."):
# the guard resolves that name to 127.0.0.1 and the server answers it (no exports available).
_VIEWER_HOST = "datasets-server.127.0.0.1"
_LOCAL_HOSTS = {None, "", "127.0.0.1", "localhost", "::1", b"127.0.0.1", b"localhost", b"::1"}


def _now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%S.%f")[:-3] + "Z"


def _git_oid(data: bytes) -> str:
    return hashlib.sha1(b"blob %d\0" % len(data) + data).hexdigest()


def _new_sha() -> str:
    return (uuid.uuid4().hex + uuid.uuid4().hex)[:40]


@dataclass(frozen=True)
class _Blob:
    content: bytes
    lfs: bool
    sha256: str
    oid: str  # git blob id (of the LFS pointer file for LFS files, as on the real Hub)
    pointer_size: int

    @classmethod
    def make(cls, content: bytes, lfs: bool) -> "_Blob":
        sha = hashlib.sha256(content).hexdigest()
        if lfs:
            pointer = f"version https://git-lfs.github.com/spec/v1\noid sha256:{sha}\nsize {len(content)}\n".encode()
            return cls(content, True, sha, _git_oid(pointer), len(pointer))
        return cls(content, False, sha, _git_oid(content), 0)


@dataclass
class _Commit:
    sha: str
    parent: str | None
    title: str
    message: str
    date: str
    files: dict[str, _Blob]


@dataclass
class _Repo:
    repo_type: str
    repo_id: str
    private: bool
    created_at: str
    commits: dict[str, _Commit] = field(default_factory=dict)
    branches: dict[str, str] = field(default_factory=dict)  # name (or "refs/pr/N") -> commit sha
    tags: dict[str, str] = field(default_factory=dict)
    num_prs: int = 0


class _HttpError(Exception):
    def __init__(self, status: int, message: str, code: str | None = None, headers: dict | None = None):
        super().__init__(message)
        self.status, self.message, self.code, self.headers = status, message, code, headers or {}


class FakeHub:
    """In-memory Hub behind a ``ThreadingHTTPServer`` on 127.0.0.1.

    Args:
        user: user name returned by ``whoami`` and used as namespace when a repo id has none.
        lfs_threshold: files at least this big are LFS (the real Hub: 10 MB); so are binary
            files and paths matching the usual ``.gitattributes`` LFS patterns.
        regular_only: answer ``"regular"`` to every preupload request (no LFS at all).
        multipart_chunk_size: if set, LFS objects bigger than this are uploaded with the
            multipart protocol (parts of this size + completion call) instead of one ``PUT``.
    """

    def __init__(
        self,
        user: str = "user",
        *,
        lfs_threshold: int = 10 * 1024 * 1024,
        regular_only: bool = False,
        multipart_chunk_size: int | None = None,
    ):
        self.user = user
        self.token = FAKE_TOKEN
        self.lfs_threshold = lfs_threshold
        self.regular_only = regular_only
        self.multipart_chunk_size = multipart_chunk_size
        self.requests: list[tuple[str, str]] = []  # (method, path without query), in arrival order
        # the same requests as dicts: method, path, query (dict), headers (case-insensitive .get())
        self.request_log: list[dict[str, Any]] = []
        self.unhandled: list[tuple[str, str]] = []  # requests no route matched (answered 404)
        self.errors: list[str] = []  # tracebacks of server-side crashes (answered 500)
        self.blocked_hosts: list[str] = []  # non-local hosts something tried to reach while active
        self._lock = threading.RLock()
        self._repos: dict[tuple[str, str], _Repo] = {}
        self._lfs: dict[str, bytes] = {}
        self._parts: dict[tuple[str, int], bytes] = {}
        self._server: ThreadingHTTPServer | None = None
        self._thread: threading.Thread | None = None

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> "FakeHub":
        hub = self

        class Handler(_Handler):
            pass

        Handler.hub = hub
        self._server = _Server(("127.0.0.1", 0), Handler)
        self._thread = threading.Thread(target=self._server.serve_forever, name="fake-hub", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        if self._server is not None:
            self._server.shutdown()
            self._server.server_close()
            self._thread.join(timeout=5)
            self._server = self._thread = None

    def __enter__(self) -> "FakeHub":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    @property
    def port(self) -> int:
        assert self._server is not None, "server not started"
        return self._server.server_address[1]

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    # ------------------------------------------------------------------ inspection helpers
    def repo_exists(self, repo_id: str, repo_type: str = "model") -> bool:
        with self._lock:
            return (repo_type, repo_id) in self._repos

    def files(self, repo_id: str, repo_type: str = "model", revision: str = "main") -> dict[str, bytes]:
        """``{path: content}`` of the repo at ``revision`` (includes the Hub's ``.gitattributes``)."""
        with self._lock:
            commit = self._commit(self._repo(repo_type, repo_id), revision)
            return {p: b.content for p, b in sorted(commit.files.items())}

    def lfs_paths(self, repo_id: str, repo_type: str = "model", revision: str = "main") -> set[str]:
        """Paths of the repo that were committed as LFS files."""
        with self._lock:
            commit = self._commit(self._repo(repo_type, repo_id), revision)
            return {p for p, b in commit.files.items() if b.lfs}

    def commits(self, repo_id: str, repo_type: str = "model", revision: str = "main") -> list[dict[str, Any]]:
        """Commits reachable from ``revision``, newest first: ``{"oid", "title", "message", "files"}``."""
        with self._lock:
            repo = self._repo(repo_type, repo_id)
            out, commit = [], self._commit(repo, revision)
            while commit is not None:
                out.append({"oid": commit.sha, "title": commit.title, "message": commit.message,
                            "files": sorted(commit.files)})
                commit = repo.commits.get(commit.parent) if commit.parent else None
            return out

    def branches(self, repo_id: str, repo_type: str = "model") -> dict[str, str]:
        with self._lock:
            return dict(self._repo(repo_type, repo_id).branches)

    def create_repo(
        self, repo_id: str, repo_type: str = "model", files: dict[str, bytes | str] | None = None,
        private: bool = False,
    ) -> None:
        """Seed a repo directly (no HTTP), e.g. to test downloads of something never pushed."""
        with self._lock:
            self._create_repo(repo_type, repo_id, private)
            if files:
                repo = self._repos[(repo_type, repo_id)]
                head = repo.commits[repo.branches["main"]]
                new = dict(head.files)
                for path, data in files.items():
                    data = data.encode() if isinstance(data, str) else bytes(data)
                    new[path] = _Blob.make(data, self._is_lfs(path, data[:512], len(data)))
                self._add_commit(repo, "main", head.sha, "Seed files", "", new)

    def clear_requests(self) -> None:
        with self._lock:
            self.requests.clear()
            self.request_log.clear()
            self.unhandled.clear()

    # ------------------------------------------------------------------ patching
    @contextlib.contextmanager
    def activate(self, cache_dir: str | os.PathLike | None = None, strict_network: bool = True) -> Iterator["FakeHub"]:
        """Point huggingface_hub / datasets / transformers at this server; undo everything on exit.

        ``cache_dir`` receives the hub and datasets caches (a temporary dir if not given) so that
        downloads neither read nor pollute the real caches.  With ``strict_network`` the exit
        raises if anything tried to resolve a non-local host meanwhile.
        """
        tmp = None
        if cache_dir is None:
            tmp = tempfile.TemporaryDirectory(prefix="fake_hub_")
            cache_dir = tmp.name
        cache = Path(cache_dir)
        from huggingface_hub.utils import _http

        mp = pytest.MonkeyPatch()
        original_factory = _http._GLOBAL_CLIENT_FACTORY
        try:
            self._patch(mp, cache)
            yield self
        finally:
            try:
                _http.set_client_factory(original_factory)  # also closes the shared client and its sockets
            finally:
                mp.undo()
                self._forget_cached_clients()
                if tmp is not None:
                    tmp.cleanup()
        if strict_network and self.blocked_hosts:
            raise AssertionError(f"fake_hub: something tried to reach non-local hosts: {self.blocked_hosts}")

    def _patch(self, mp: pytest.MonkeyPatch, cache: Path):
        import huggingface_hub
        from huggingface_hub import constants, hf_api, hf_file_system
        from huggingface_hub.utils import _http

        url = self.url
        for key, value in {
            "HF_ENDPOINT": url, "HF_HUB_OFFLINE": "0", "HF_DATASETS_OFFLINE": "0", "HF_TOKEN": self.token,
            "HF_HUB_DISABLE_XET": "1", "HF_HUB_DISABLE_TELEMETRY": "1", "HF_HUB_CACHE": str(cache / "hub"),
            "HF_DATASETS_CACHE": str(cache / "datasets"),
        }.items():
            mp.setenv(key, value)  # for code that reads the environment at call time (peft) or import time
        for key in ("TRANSFORMERS_OFFLINE", "HUGGING_FACE_HUB_TOKEN", "HF_HUB_ENABLE_HF_TRANSFER"):
            mp.delenv(key, raising=False)

        for name, value in {
            "ENDPOINT": url,
            "HUGGINGFACE_CO_URL_TEMPLATE": url + "/{repo_id}/resolve/{revision}/{filename}",
            "HF_HUB_OFFLINE": False,
            "HF_HUB_DISABLE_XET": True,  # the server speaks LFS, not Xet (hf_xet is installed)
            "HF_HUB_DISABLE_TELEMETRY": True,  # also skips the agent-registry fetch in the user agent
            "HF_HUB_CACHE": str(cache / "hub"),
            "HF_TOKEN_PATH": str(cache / "token"),
            "HF_STORED_TOKENS_PATH": str(cache / "stored_tokens"),
            "AGENT_HARNESSES_PATH": str(cache / "agent_harnesses.json"),
        }.items():
            if hasattr(constants, name):
                mp.setattr(constants, name, value)
        if hasattr(huggingface_hub, "HUGGINGFACE_CO_URL_TEMPLATE"):
            mp.setattr(huggingface_hub, "HUGGINGFACE_CO_URL_TEMPLATE", constants.HUGGINGFACE_CO_URL_TEMPLATE,
                       raising=False)
        # HfApi / HfFileSystem instances created at import time captured the old endpoint.
        mp.setattr(hf_api.api, "endpoint", url)
        mp.setattr(hf_file_system.hffs, "endpoint", url)
        mp.setattr(hf_file_system.hffs._api, "endpoint", url)
        self._forget_cached_clients()

        with contextlib.suppress(ImportError):
            import transformers.utils.hub as tf_hub

            if hasattr(tf_hub, "_hf_api"):
                mp.setattr(tf_hub, "_hf_api", None)  # cached HfApi(): rebuilt with the new endpoint
        with contextlib.suppress(ImportError):
            import datasets.config as ds_config

            for name, value in {
                "HF_ENDPOINT": url,
                "HUB_DATASETS_URL": url + "/datasets/{repo_id}/resolve/{revision}/{path}",
                "HF_HUB_OFFLINE": False,
                "HF_DATASETS_OFFLINE": False,
                "HF_UPDATE_DOWNLOAD_COUNTS": False,  # would HEAD an S3 bucket
                "HF_DATASETS_CACHE": cache / "datasets",
            }.items():
                if hasattr(ds_config, name):
                    mp.setattr(ds_config, name, value)

        # Network guard: only local hosts may be resolved/contacted while active.
        real_getaddrinfo = socket.getaddrinfo

        def guarded_getaddrinfo(host, *args, **kwargs):
            if host in (_VIEWER_HOST, _VIEWER_HOST.encode()):  # datasets derives it from HF_ENDPOINT
                host = "127.0.0.1"
            if host not in _LOCAL_HOSTS:
                self.blocked_hosts.append(host.decode() if isinstance(host, bytes) else str(host))
                raise socket.gaierror(socket.EAI_NONAME, f"fake_hub: refusing to resolve non-local host {host!r}")
            return real_getaddrinfo(host, *args, **kwargs)

        mp.setattr(socket, "getaddrinfo", guarded_getaddrinfo)

        def client_factory():
            client = _http.default_client_factory()
            client.event_hooks["request"].append(self._check_request_host)
            return client

        _http.set_client_factory(client_factory)

    def _check_request_host(self, request) -> None:
        if request.url.host not in ("127.0.0.1", "localhost", _VIEWER_HOST) or request.url.port != self.port:
            self.blocked_hosts.append(str(request.url))
            raise RuntimeError(f"fake_hub: request to {request.url} outside the fake hub at {self.url}")

    def _forget_cached_clients(self) -> None:
        from huggingface_hub import HfFileSystem

        HfFileSystem.clear_instance_cache()  # fsspec-cached instances keep endpoint + dircache
        tf_hub = sys.modules.get("transformers.utils.hub")
        if tf_hub is not None and getattr(getattr(tf_hub, "_hf_api", None), "endpoint", None) == self.url:
            tf_hub._hf_api = None  # cached while active by code imported after activation

    # ------------------------------------------------------------------ state (call with lock held)
    def _repo(self, repo_type: str, repo_id: str) -> _Repo:
        repo = self._repos.get((repo_type, repo_id))
        if repo is None:
            raise _HttpError(404, f"Repository Not Found: {repo_type} {repo_id}", "RepoNotFound")
        return repo

    def _resolve(self, repo: _Repo, revision: str) -> str:
        if revision in repo.branches:
            return repo.branches[revision]
        if revision in repo.tags:
            return repo.tags[revision]
        if revision.startswith("refs/heads/") and revision[11:] in repo.branches:
            return repo.branches[revision[11:]]
        if revision in repo.commits:
            return revision
        raise _HttpError(404, f"Invalid rev id: {revision}", "RevisionNotFound")

    def _commit(self, repo: _Repo, revision: str) -> _Commit:
        return repo.commits[self._resolve(repo, revision)]

    def _create_repo(self, repo_type: str, repo_id: str, private: bool) -> _Repo:
        if (repo_type, repo_id) in self._repos:
            raise _HttpError(409, "You already created this repo")
        repo = _Repo(repo_type, repo_id, private, _now())
        self._repos[(repo_type, repo_id)] = repo
        self._add_commit(repo, "main", None, "initial commit", "",
                         {".gitattributes": _Blob.make(_GITATTRIBUTES, False)})
        return repo

    def _add_commit(self, repo: _Repo, branch: str, parent: str | None, title: str, message: str,
                    files: dict[str, _Blob]) -> _Commit:
        commit = _Commit(_new_sha(), parent, title, message, _now(), files)
        repo.commits[commit.sha] = commit
        repo.branches[branch] = commit.sha
        return commit

    def _is_lfs(self, path: str, sample: bytes, size: int) -> bool:
        if self.regular_only or size == 0:
            return False
        name = path.rsplit("/", 1)[-1]
        return (size >= self.lfs_threshold or b"\0" in sample
                or any(fnmatch.fnmatch(name, p) or fnmatch.fnmatch(path, p) for p in _LFS_PATTERNS))

    def _repo_url(self, repo: _Repo) -> str:
        return f"{self.url}/{_TYPE_PREFIX[repo.repo_type]}{repo.repo_id}"


class _Server(ThreadingHTTPServer):
    daemon_threads = True
    allow_reuse_address = True

    def server_bind(self):  # skip HTTPServer's socket.getfqdn() (reverse DNS lookup)
        socketserver.TCPServer.server_bind(self)
        self.server_name, self.server_port = self.server_address[:2]


def _file_entry(path: str, blob: _Blob) -> dict[str, Any]:
    entry: dict[str, Any] = {"type": "file", "oid": blob.oid, "size": len(blob.content), "path": path}
    if blob.lfs:
        entry["lfs"] = {"oid": blob.sha256, "size": len(blob.content), "pointerSize": blob.pointer_size}
    return entry


def _dir_entry(path: str, commit: _Commit) -> dict[str, Any]:
    return {"type": "directory", "oid": hashlib.sha1(f"{commit.sha}:{path}".encode()).hexdigest(),
            "size": 0, "path": path}


class _Handler(BaseHTTPRequestHandler):
    hub: FakeHub
    protocol_version = "HTTP/1.1"
    server_version = "FakeHub/1.0"

    def log_message(self, format, *args):  # keep pytest output clean
        pass

    # -------------------------------------------------------------- plumbing
    def do_GET(self):
        self._dispatch("GET")

    def do_HEAD(self):
        self._dispatch("HEAD")

    def do_POST(self):
        self._dispatch("POST")

    def do_PUT(self):
        self._dispatch("PUT")

    def do_DELETE(self):
        self._dispatch("DELETE")

    def do_PATCH(self):
        self._dispatch("PATCH")

    def _body(self) -> bytes:
        if getattr(self, "_cached_body", None) is not None:
            return self._cached_body
        if "chunked" in self.headers.get("Transfer-Encoding", "").lower():
            chunks = []
            while True:
                size = int(self.rfile.readline().split(b";")[0].strip() or b"0", 16)
                if size == 0:
                    while self.rfile.readline() not in (b"\r\n", b"\n", b""):
                        pass
                    break
                chunks.append(self.rfile.read(size))
                self.rfile.readline()
            body = b"".join(chunks)
        else:
            body = self.rfile.read(int(self.headers.get("Content-Length") or 0))
        self._cached_body = body
        return body

    def _json_body(self) -> Any:
        body = self._body()
        return json.loads(body) if body else {}

    def _send(self, status: int, body: bytes | Any = b"", headers: dict | None = None,
              content_type: str = "application/json") -> None:
        if not isinstance(body, bytes):
            body = json.dumps(body).encode()
        self.send_response(status)
        self.send_header("Content-Type", content_type)
        self.send_header("Content-Length", str(len(body)))
        for key, value in (headers or {}).items():
            self.send_header(key, value)
        self.end_headers()
        if self.command != "HEAD":
            self.wfile.write(body)

    def _dispatch(self, method: str) -> None:
        self._cached_body = None
        hub = self.hub
        split = urlsplit(self.path)
        self.query = {k: v[-1] for k, v in parse_qs(split.query).items()}
        viewer = self.headers.get("Host", "").split(":")[0] == _VIEWER_HOST
        logged_path = ("datasets-server:" if viewer else "") + split.path
        with hub._lock:
            hub.requests.append((method, logged_path))
            hub.request_log.append({"method": method, "path": logged_path, "query": dict(self.query),
                                    "headers": self.headers})
        if viewer:
            self._body()
            self._send(404, {"error": "fake_hub: the dataset viewer has no exports"})
            return
        segs = [unquote(s) for s in split.path.split("/")[1:]]
        try:
            handled = self._route(method, segs)
            if not handled:
                with hub._lock:
                    hub.unhandled.append((method, split.path))
                self._body()
                self._send(404, {"error": f"fake_hub: no route for {method} {split.path}"})
        except _HttpError as e:
            self._body()
            headers = {"X-Error-Message": e.message, **e.headers}
            if e.code:
                headers["X-Error-Code"] = e.code
            self._send(e.status, {"error": e.message}, headers)
        except (BrokenPipeError, ConnectionResetError):
            pass
        except Exception:
            tb = traceback.format_exc()
            with hub._lock:
                hub.errors.append(tb)
            self.close_connection = True  # the request body may not have been read
            self._send(500, {"error": tb})

    def _require_auth(self) -> None:
        auth = self.headers.get("Authorization", "")
        if not auth.lower().startswith("bearer ") or not auth[7:].strip():
            raise _HttpError(401, "Invalid credentials in Authorization header")

    def _route(self, method: str, segs: list[str]) -> bool:
        if segs and segs[-1] == "":
            segs = segs[:-1]
        if segs[:1] == ["api"]:
            return self._route_api(method, segs[1:])
        if segs[:1] == ["_fake_lfs"]:
            return self._route_lfs_storage(method, segs[1:])
        # Git LFS batch API: /{prefix}{ns}/{name}.git/info/lfs/objects/batch
        repo_type = "model"
        if segs and segs[0] in _PLURAL_TO_TYPE and segs[0] != "models":
            repo_type, segs = _PLURAL_TO_TYPE[segs[0]], segs[1:]
        if len(segs) == 6 and segs[1].endswith(".git") and segs[2:] == ["info", "lfs", "objects", "batch"]:
            if method == "POST":
                self._lfs_batch(repo_type, f"{segs[0]}/{segs[1][:-4]}")
                return True
        # /{prefix}{ns}/{name}/resolve/{revision}/{path}
        if len(segs) >= 5 and segs[2] == "resolve" and method in ("GET", "HEAD"):
            self._resolve_file(repo_type, f"{segs[0]}/{segs[1]}", segs[3], "/".join(segs[4:]))
            return True
        return False

    # -------------------------------------------------------------- /api
    def _route_api(self, method: str, segs: list[str]) -> bool:
        hub = self.hub
        if segs == ["whoami-v2"] and method == "GET":
            self._require_auth()
            self._send(200, {
                "type": "user", "id": "0" * 24, "name": hub.user, "fullname": hub.user, "email": None,
                "emailVerified": False, "canPay": False, "isPro": False, "periodEnd": None, "avatarUrl": "",
                "orgs": [], "auth": {"type": "access_token",
                                     "accessToken": {"displayName": "fake_hub", "role": "write",
                                                     "createdAt": _now()}},
            })
            return True
        if segs == ["repos", "create"] and method == "POST":
            self._require_auth()
            payload = self._json_body()
            repo_type = payload.get("type") or "model"
            repo_id = f"{payload.get('organization') or hub.user}/{payload['name']}"
            private = payload.get("visibility", "private" if payload.get("private") else "public") != "public"
            with hub._lock:
                repo = hub._create_repo(repo_type, repo_id, private)
                url = hub._repo_url(repo)
            self._send(200, {"url": url, "name": repo_id, "id": "0" * 24})
            return True
        if segs == ["repos", "delete"] and method == "DELETE":
            self._require_auth()
            payload = self._json_body()
            key = (payload.get("type") or "model", f"{payload.get('organization') or hub.user}/{payload['name']}")
            with hub._lock:
                hub._repo(*key)
                del hub._repos[key]
            self._send(200, {})
            return True
        if segs == ["validate-yaml"] and method == "POST":
            self._body()
            self._send(200, {"errors": [], "warnings": []})
            return True
        if segs == ["agent-harnesses"]:
            self._send(200, {"standardEnvVars": [], "harnesses": {}})
            return True
        if segs[:1] == ["telemetry"]:
            self._body()
            self._send(200, {})
            return True
        if len(segs) >= 3 and segs[0] in _PLURAL_TO_TYPE:
            return self._route_repo_api(method, _PLURAL_TO_TYPE[segs[0]], f"{segs[1]}/{segs[2]}", segs[3:])
        return False

    def _route_repo_api(self, method: str, repo_type: str, repo_id: str, rest: list[str]) -> bool:
        hub = self.hub
        action, args = (rest[0], rest[1:]) if rest else ("", [])
        if action == "" and method == "GET":
            self._repo_info(repo_type, repo_id, "main")
        elif action == "revision" and method == "GET" and args:
            self._repo_info(repo_type, repo_id, "/".join(args))
        elif action == "preupload" and method == "POST" and args:
            self._preupload(repo_type, repo_id, "/".join(args))
        elif action == "commit" and method == "POST" and args:
            self._commit(repo_type, repo_id, "/".join(args))
        elif action == "tree" and method == "GET" and args:
            self._tree(repo_type, repo_id, args[0], "/".join(args[1:]))
        elif action == "paths-info" and method == "POST" and args:
            self._paths_info(repo_type, repo_id, "/".join(args))
        elif action == "commits" and method == "GET" and args:
            self._list_commits(repo_type, repo_id, "/".join(args))
        elif action == "refs" and method == "GET":
            self._refs(repo_type, repo_id)
        elif action == "branch" and args and method in ("POST", "DELETE"):
            self._require_auth()
            branch = "/".join(args)
            payload = self._json_body()
            with hub._lock:
                repo = hub._repo(repo_type, repo_id)
                if method == "DELETE":
                    if branch not in repo.branches:
                        raise _HttpError(404, f"Invalid rev id: {branch}", "RevisionNotFound")
                    del repo.branches[branch]
                else:
                    if branch in repo.branches:
                        raise _HttpError(409, f"Reference already exists: refs/heads/{branch}")
                    repo.branches[branch] = hub._resolve(repo, payload.get("startingPoint") or "main")
            self._send(200, {})
        elif action == "settings" and method == "PUT":
            self._require_auth()
            payload = self._json_body()
            with hub._lock:
                repo = hub._repo(repo_type, repo_id)
                if "private" in payload:
                    repo.private = bool(payload["private"])
                if "visibility" in payload:
                    repo.private = payload["visibility"] != "public"
            self._send(200, {})
        else:
            return False
        return True

    def _repo_info(self, repo_type: str, repo_id: str, revision: str) -> None:
        hub = self.hub
        with hub._lock:
            repo = hub._repo(repo_type, repo_id)
            commit = hub._commit(repo, revision)
            blobs = self.query.get("blobs", "").lower() in ("1", "true")
            siblings = []
            for path, blob in sorted(commit.files.items()):
                sib: dict[str, Any] = {"rfilename": path}
                if blobs:
                    sib.update(size=len(blob.content), blobId=blob.oid)
                    if blob.lfs:
                        sib["lfs"] = {"sha256": blob.sha256, "size": len(blob.content),
                                      "pointerSize": blob.pointer_size}
                siblings.append(sib)
            info = {
                "_id": hashlib.sha1(repo_id.encode()).hexdigest()[:24], "id": repo_id,
                "author": repo_id.split("/")[0], "sha": commit.sha, "lastModified": commit.date,
                "createdAt": repo.created_at, "private": repo.private, "gated": False, "disabled": False,
                "downloads": 0, "likes": 0, "tags": [], "siblings": siblings,
                "usedStorage": sum(len(b.content) for b in commit.files.values()),
            }
            if repo_type == "model":
                info["modelId"] = repo_id
        self._send(200, info)

    def _preupload(self, repo_type: str, repo_id: str, revision: str) -> None:
        self._require_auth()
        hub = self.hub
        payload = self._json_body()
        with hub._lock:
            repo = hub._repo(repo_type, repo_id)
            commit = hub._commit(repo, revision)
            out = []
            for f in payload.get("files", []):
                path, size = f["path"], int(f["size"])
                sample = base64.b64decode(f.get("sample") or "")
                lfs = hub._is_lfs(path, sample, size)
                existing = commit.files.get(path)
                oid = None
                if existing is not None:
                    oid = existing.sha256 if lfs else _git_oid(existing.content)
                out.append({"path": path, "uploadMode": "lfs" if lfs else "regular", "shouldIgnore": False,
                            "oid": oid})
        self._send(200, {"files": out, "commitOid": commit.sha})

    def _lfs_batch(self, repo_type: str, repo_id: str) -> None:
        self._require_auth()
        hub = self.hub
        payload = self._json_body()
        with hub._lock:
            hub._repo(repo_type, repo_id)
        if payload.get("operation") != "upload":
            raise _HttpError(422, "fake_hub only implements LFS uploads")
        objects = []
        chunk = hub.multipart_chunk_size
        multipart = chunk is not None and "multipart" in payload.get("transfers", ["basic"])
        for obj in payload.get("objects", []):
            oid, size = obj["oid"], int(obj["size"])
            entry: dict[str, Any] = {"oid": oid, "size": size, "authenticated": True}
            with hub._lock:
                present = oid in hub._lfs and len(hub._lfs[oid]) == size
            if not present:
                base = f"{hub.url}/_fake_lfs/{oid}"
                if multipart and size > chunk:
                    n_parts = -(-size // chunk)
                    header = {"chunk_size": str(chunk)}
                    header.update({str(i): f"{base}/part/{i}" for i in range(1, n_parts + 1)})
                    upload = {"href": f"{base}/complete", "header": header}
                else:
                    upload = {"href": base}
                entry["actions"] = {"upload": upload, "verify": {"href": f"{base}/verify"}}
            objects.append(entry)
        self._send(200, {"transfer": "multipart" if multipart else "basic", "objects": objects},
                   content_type="application/vnd.git-lfs+json")

    def _commit(self, repo_type: str, repo_id: str, revision: str) -> None:
        self._require_auth()
        hub = self.hub
        lines = [json.loads(line) for line in self._body().splitlines() if line.strip()]
        header = next((item["value"] for item in lines if item.get("key") == "header"), {})
        create_pr = self.query.get("create_pr", "") in ("1", "true", "True")
        with hub._lock:
            repo = hub._repo(repo_type, repo_id)
            head = hub._commit(repo, revision)
            parent = header.get("parentCommit")
            if parent and not create_pr and parent != head.sha:
                raise _HttpError(412, f"Parent commit {parent} is not the head of {revision} ({head.sha})")
            files = dict(head.files)
            for item in lines:
                key, value = item.get("key"), item.get("value", {})
                if key == "file":
                    content = base64.b64decode(value["content"]) if value.get("encoding") == "base64" \
                        else value["content"].encode()
                    files[value["path"]] = _Blob.make(content, False)
                elif key == "lfsFile":
                    content = hub._lfs.get(value["oid"])
                    if content is None:
                        raise _HttpError(422, f"LFS object {value['oid']} for {value['path']} was never uploaded")
                    files[value["path"]] = _Blob.make(content, True)
                elif key == "deletedFile":
                    if files.pop(value["path"], None) is None:
                        raise _HttpError(404, f"File not found: {value['path']}", "EntryNotFound")
                elif key == "deletedFolder":
                    prefix = value["path"].rstrip("/") + "/"
                    doomed = [p for p in files if p.startswith(prefix)]
                    if not doomed:
                        raise _HttpError(404, f"Folder not found: {value['path']}", "EntryNotFound")
                    for p in doomed:
                        del files[p]
                elif key != "header":
                    raise _HttpError(400, f"fake_hub: unknown commit operation {key!r}")
            branch, pr_url = revision, None
            if create_pr:
                repo.num_prs += 1
                branch = f"refs/pr/{repo.num_prs}"
                pr_url = f"{hub._repo_url(repo)}/discussions/{repo.num_prs}"
            elif revision not in repo.branches:
                raise _HttpError(400, f"Cannot commit to {revision}: not a branch")
            commit = hub._add_commit(repo, branch, head.sha, header.get("summary", ""),
                                     header.get("description", ""), files)
            url = hub._repo_url(repo)
        self._send(200, {"success": True, "commitOid": commit.sha, "commitUrl": f"{url}/commit/{commit.sha}",
                         "commitMessage": commit.title, "hookOutput": "", "pullRequestUrl": pr_url})

    def _tree(self, repo_type: str, repo_id: str, revision: str, path: str) -> None:
        hub = self.hub
        recursive = self.query.get("recursive", "").lower() in ("1", "true")
        expand = self.query.get("expand", "").lower() in ("1", "true")
        path = path.strip("/")
        prefix = path + "/" if path else ""
        with hub._lock:
            repo = hub._repo(repo_type, repo_id)
            commit = hub._commit(repo, revision)
            files = {p: b for p, b in commit.files.items() if p.startswith(prefix)}
            if path and not files:
                raise _HttpError(404, f"Entry not found: {path}", "EntryNotFound",
                                 {"X-Repo-Commit": commit.sha})
            dirs: set[str] = set()
            entries = []
            for p, blob in sorted(files.items()):
                rel_parts = p[len(prefix):].split("/")
                for depth in range(1, len(rel_parts)):
                    if depth > 1 and not recursive:
                        break
                    dirs.add(prefix + "/".join(rel_parts[:depth]))
                if recursive or len(rel_parts) == 1:
                    entries.append(_file_entry(p, blob))
            entries = [_dir_entry(d, commit) for d in sorted(dirs)] + entries
            if expand:
                for e in entries:
                    e["lastCommit"] = {"id": commit.sha, "title": commit.title, "date": commit.date}
        self._send(200, entries)

    def _paths_info(self, repo_type: str, repo_id: str, revision: str) -> None:
        hub = self.hub
        body = self._body().decode()
        if self.headers.get("Content-Type", "").startswith("application/json"):
            data = json.loads(body or "{}")
            paths, expand = data.get("paths", []), bool(data.get("expand"))
        else:
            form = parse_qs(body)
            paths = form.get("paths", [])
            expand = form.get("expand", ["false"])[-1].lower() in ("1", "true")
        with hub._lock:
            repo = hub._repo(repo_type, repo_id)
            commit = hub._commit(repo, revision)
            out = []
            for path in paths:
                path = path.strip("/")
                if path in commit.files:
                    out.append(_file_entry(path, commit.files[path]))
                elif any(p.startswith(path + "/") for p in commit.files):
                    out.append(_dir_entry(path, commit))
            if expand:
                for e in out:
                    e["lastCommit"] = {"id": commit.sha, "title": commit.title, "date": commit.date}
        self._send(200, out)

    def _list_commits(self, repo_type: str, repo_id: str, revision: str) -> None:
        hub = self.hub
        with hub._lock:
            commits = hub.commits(repo_id, repo_type, revision)
            dates = {c.sha: c.date for c in hub._repo(repo_type, repo_id).commits.values()}
        self._send(200, [{"id": c["oid"], "title": c["title"], "message": c["message"],
                          "authors": [{"user": hub.user}], "date": dates[c["oid"]]} for c in commits])

    def _refs(self, repo_type: str, repo_id: str) -> None:
        hub = self.hub
        with hub._lock:
            repo = hub._repo(repo_type, repo_id)
            branches = [{"name": n, "ref": f"refs/heads/{n}", "targetCommit": s}
                        for n, s in repo.branches.items() if not n.startswith("refs/")]
            prs = [{"name": n, "ref": n, "targetCommit": s}
                   for n, s in repo.branches.items() if n.startswith("refs/pr/")]
            tags = [{"name": n, "ref": f"refs/tags/{n}", "targetCommit": s} for n, s in repo.tags.items()]
        self._send(200, {"branches": branches, "converts": [], "tags": tags, "pullRequests": prs})

    # -------------------------------------------------------------- downloads
    def _resolve_file(self, repo_type: str, repo_id: str, revision: str, path: str) -> None:
        hub = self.hub
        with hub._lock:
            repo = hub._repo(repo_type, repo_id)
            commit = hub._commit(repo, revision)
            blob = commit.files.get(path)
        if blob is None:
            raise _HttpError(404, f"Entry not found: {path}", "EntryNotFound", {"X-Repo-Commit": commit.sha})
        data, size = blob.content, len(blob.content)
        headers = {"X-Repo-Commit": commit.sha, "ETag": f'"{blob.oid}"', "Accept-Ranges": "bytes"}
        if blob.lfs:
            headers.update({"X-Linked-Etag": f'"{blob.sha256}"', "X-Linked-Size": str(size)})
        status = 200
        match = re.fullmatch(r"bytes=(\d*)-(\d*)", self.headers.get("Range", "").strip())
        if match and (match.group(1) or match.group(2)):
            if match.group(1):
                start = int(match.group(1))
                end = min(int(match.group(2)), size - 1) if match.group(2) else size - 1
            else:  # suffix range: last N bytes
                start, end = max(size - int(match.group(2)), 0), size - 1
            if start >= size or start > end:
                raise _HttpError(416, "Range Not Satisfiable", headers={"Content-Range": f"bytes */{size}"})
            data, status = data[start:end + 1], 206
            headers["Content-Range"] = f"bytes {start}-{end}/{size}"
        self._send(status, data, headers, content_type="application/octet-stream")

    def _route_lfs_storage(self, method: str, segs: list[str]) -> bool:
        hub = self.hub
        if not segs:
            return False
        oid = segs[0]
        if len(segs) == 1 and method == "PUT":
            data = self._body()
            if hashlib.sha256(data).hexdigest() != oid:
                raise _HttpError(400, f"Uploaded content does not match sha256 {oid}")
            with hub._lock:
                hub._lfs[oid] = data
            self._send(200, b"", content_type="text/plain")
        elif len(segs) == 1 and method in ("GET", "HEAD"):
            with hub._lock:
                data = hub._lfs.get(oid)
            if data is None:
                raise _HttpError(404, "No such LFS object")
            self._send(200, data, content_type="application/octet-stream")
        elif len(segs) == 3 and segs[1] == "part" and method == "PUT":
            data = self._body()
            with hub._lock:
                hub._parts[(oid, int(segs[2]))] = data
            self._send(200, b"", {"ETag": f'"{hashlib.md5(data).hexdigest()}"'}, content_type="text/plain")
        elif len(segs) == 2 and segs[1] == "complete" and method == "POST":
            payload = self._json_body()
            with hub._lock:
                parts = [hub._parts.pop((oid, p["partNumber"]), None) for p in payload.get("parts", [])]
                if any(p is None for p in parts):
                    raise _HttpError(400, "Missing multipart part")
                data = b"".join(parts)
                if hashlib.sha256(data).hexdigest() != oid:
                    raise _HttpError(400, f"Assembled content does not match sha256 {oid}")
                hub._lfs[oid] = data
            self._send(200, {})
        elif len(segs) == 2 and segs[1] == "verify" and method == "POST":
            self._require_auth()
            payload = self._json_body()
            with hub._lock:
                ok = oid in hub._lfs and len(hub._lfs[oid]) == int(payload.get("size", -1))
            if not ok:
                raise _HttpError(404, f"LFS object {oid} not found or wrong size")
            self._send(200, {})
        else:
            return False
        return True


@pytest.fixture
def fake_hub(tmp_path_factory) -> Iterator[FakeHub]:
    """A started :class:`FakeHub` that huggingface_hub, datasets and transformers point at.

    Yields the hub (``.url``, ``.files(repo_id, repo_type)``, ``.requests``, ...).  Endpoint,
    offline flags, token, caches, Xet/telemetry switches and the HTTP client are restored
    afterwards; the test fails if anything tried to reach a non-local host.
    """
    with FakeHub() as hub, hub.activate(cache_dir=tmp_path_factory.mktemp("fake_hub_cache")):
        yield hub
    if hub.unhandled:
        warnings.warn(f"fake_hub answered 404 to unimplemented requests: {hub.unhandled}", stacklevel=1)
    assert not hub.errors, "fake_hub server crashed:\n" + "\n".join(hub.errors)
