"""A small, real HTTP stand-in for the Hugging Face Hub (stdlib only), for offline push/pull tests.

It serves the endpoints that `huggingface_hub` 1.33 uses for `create_repo`, `upload_folder` (regular uploads
only: no LFS/Xet), `hf_hub_download`, `snapshot_download`, `repo_info`, `list_repo_files` and card validation.
Point `HF_ENDPOINT` at `MockHub.url` and set `HF_TOKEN` to any string. Serve by hand: `python
tests/helpers/mock_hub.py --root DIR`.
"""

from __future__ import annotations

import argparse
import base64
import hashlib
import json
import re
import shutil
import threading
import time
from dataclasses import dataclass, field
from email.utils import formatdate
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from urllib.parse import parse_qs, unquote, urlsplit

MAX_BODY_BYTES = 1 << 30  # a request body above 1 GiB is refused (413) instead of being read
REPO_TYPES = {"models": "model", "datasets": "dataset"}
_RESOLVE = re.compile(r"^/(?:(datasets)/)?([^/]+)/([^/]+)/resolve/([^/]+)/(.+)$")
_API_REPO = re.compile(r"^/api/(models|datasets)/([^/]+)/([^/]+)(?:/(.*))?$")


def git_blob_oid(data: bytes) -> str:
    """The git blob sha1, which huggingface_hub compares with its local oid to skip unchanged files."""
    return hashlib.sha1(b"blob %d\0" % len(data) + data).hexdigest()


@dataclass
class Commit:
    oid: str
    title: str
    files: dict[str, str]  # path in repo -> blob oid
    date: str = field(default_factory=lambda: time.strftime("%Y-%m-%dT%H:%M:%S.000Z", time.gmtime()))


@dataclass
class Repo:
    repo_type: str
    repo_id: str
    private: bool
    commits: list[Commit] = field(default_factory=list)

    @property
    def head(self) -> Commit | None:
        return self.commits[-1] if self.commits else None


class HubState:
    """Repos, commits and content-addressed blobs under `root`; the latest snapshot is mirrored to
    root/repos."""

    def __init__(self, root: Path):
        self.root = Path(root)
        (self.root / "blobs").mkdir(parents=True, exist_ok=True)
        self.repos: dict[tuple[str, str], Repo] = {}
        self.requests: list[tuple[str, str]] = []  # (method, path) of every request, in order
        self.lock = threading.Lock()

    def blob(self, oid: str) -> bytes:
        return (self.root / "blobs" / oid).read_bytes()

    def commit(self, repo: Repo, title: str, added: dict[str, bytes], deleted: list[str]) -> Commit:
        files = dict(repo.head.files) if repo.head else {}
        for path in deleted:
            if path.endswith("/"):
                files = {p: o for p, o in files.items() if not p.startswith(path)}
            else:
                files.pop(path, None)
        for path, data in added.items():
            oid = git_blob_oid(data)
            blob = self.root / "blobs" / oid
            if not blob.exists():
                blob.write_bytes(data)
            files[path] = oid
        parent = repo.head.oid if repo.head else ""
        digest = hashlib.sha1(json.dumps([parent, title, sorted(files.items())]).encode()).hexdigest()
        commit = Commit(oid=digest, title=title, files=files)
        repo.commits.append(commit)
        self._mirror(repo)
        return commit

    def _mirror(self, repo: Repo) -> None:
        target = self.root / "repos" / f"{repo.repo_type}s" / repo.repo_id
        if target.exists():
            shutil.rmtree(target)
        for path, oid in repo.head.files.items():
            dest = target / path
            dest.parent.mkdir(parents=True, exist_ok=True)
            dest.write_bytes(self.blob(oid))


class _Handler(BaseHTTPRequestHandler):
    server: _Server
    protocol_version = "HTTP/1.1"  # keep-alive, as httpx expects; every response carries Content-Length

    def log_message(self, fmt, *args):  # quiet: tests read `MockHub.requests` instead
        pass

    # Plumbing -------------------------------------------------------------------------------------------
    @property
    def state(self) -> HubState:
        return self.server.state

    def _send(self, status: int, body: bytes = b"", content_type: str = "application/json", headers=None):
        self.send_response(status)
        self.send_header("Content-Type", content_type)
        self.send_header("Content-Length", str(len(body)))
        for key, value in (headers or {}).items():
            self.send_header(key, value)
        self.end_headers()
        if self.command != "HEAD" and body:
            self.wfile.write(body)

    def _json(self, status: int, obj, headers=None):
        self._send(status, json.dumps(obj).encode(), headers=headers)

    def _error(self, status: int, code: str | None, message: str, headers=None):
        extra = dict(headers or {})
        if code:
            extra["X-Error-Code"] = code
        extra["X-Error-Message"] = message
        self._json(status, {"error": message}, headers=extra)

    def _body(self) -> bytes | None:
        length = self.headers.get("Content-Length")
        if length is None:
            self._error(HTTPStatus.LENGTH_REQUIRED, None, "Content-Length required")
            self.close_connection = True  # the unread body would be parsed as the next request
            return None
        if int(length) > MAX_BODY_BYTES:
            self._error(HTTPStatus.REQUEST_ENTITY_TOO_LARGE, None, f"body over {MAX_BODY_BYTES} bytes")
            self.close_connection = True
            return None
        return self.rfile.read(int(length))

    def _record(self):
        with self.state.lock:
            self.state.requests.append((self.command, urlsplit(self.path).path))

    def _repo(self, kind: str, ns: str, name: str) -> Repo | None:
        return self.state.repos.get((REPO_TYPES[kind], f"{ns}/{name}"))

    def _revision(self, repo: Repo, revision: str) -> Commit | None:
        revision = unquote(revision)
        if revision == "main":
            return repo.head
        return next((c for c in repo.commits if c.oid == revision), None)

    # Verbs ----------------------------------------------------------------------------------------------
    def do_HEAD(self):  # noqa: N802
        self._record()
        self._resolve_or_api()

    def do_GET(self):  # noqa: N802
        self._record()
        self._resolve_or_api()

    def do_POST(self):  # noqa: N802
        self._record()
        path = urlsplit(self.path).path
        body = self._body()
        if body is None:
            return
        with self.state.lock:
            if path == "/api/repos/create":
                return self._create_repo(json.loads(body or b"{}"))
            if path == "/api/validate-yaml":
                return self._validate_yaml(json.loads(body or b"{}"))
            match = _API_REPO.match(path)
            if match and match.group(4):
                kind, ns, name, rest = match.groups()
                action, _, revision = rest.partition("/")
                repo = self._repo(kind, ns, name)
                if repo is None:
                    return self._error(404, "RepoNotFound", f"Repository {ns}/{name} not found")
                if action == "preupload":
                    return self._preupload(repo, revision, json.loads(body))
                if action == "commit":
                    return self._commit(repo, revision, body)
                if action == "paths-info":
                    return self._paths_info(repo, revision, body)
        self._error(404, None, f"mock hub: no POST route for {path}")

    # Read side ------------------------------------------------------------------------------------------
    def _resolve_or_api(self):
        url = urlsplit(self.path)
        path = url.path
        with self.state.lock:
            match = _RESOLVE.match(path)
            if match:
                kind = "datasets" if match.group(1) else "models"
                return self._serve_file(
                    kind, match.group(2), match.group(3), match.group(4), unquote(match.group(5))
                )
            if path == "/api/whoami-v2":
                return self._json(
                    200, {"type": "user", "name": "mock-user", "auth": {"type": "access_token"}}
                )
            match = _API_REPO.match(path)
            if match:
                kind, ns, name, rest = match.groups()
                repo = self._repo(kind, ns, name)
                if repo is None:
                    return self._error(404, "RepoNotFound", f"Repository {ns}/{name} not found")
                rest = rest or ""
                if rest == "" or rest.startswith("revision/"):
                    return self._repo_info(repo, rest.partition("/")[2] or "main")
                if rest.startswith("tree/"):
                    revision, _, sub = rest[len("tree/") :].partition("/")
                    recursive = parse_qs(url.query).get("recursive", ["false"])[0].lower() == "true"
                    return self._tree(repo, revision, unquote(sub), recursive)
                if rest == "refs":
                    head = repo.head.oid if repo.head else None
                    branches = (
                        [{"name": "main", "ref": "refs/heads/main", "targetCommit": head}] if head else []
                    )
                    return self._json(200, {"branches": branches, "tags": [], "converts": []})
        self._error(404, None, f"mock hub: no GET route for {path}")

    def _serve_file(self, kind, ns, name, revision, filename):
        repo = self._repo(kind, ns, name)
        if repo is None:
            return self._error(404, "RepoNotFound", f"Repository {ns}/{name} not found")
        commit = self._revision(repo, revision)
        if commit is None:
            return self._error(404, "RevisionNotFound", f"Revision {revision} not found")
        oid = commit.files.get(filename)
        if oid is None:
            return self._error(
                404, "EntryNotFound", f"{filename} not found", headers={"X-Repo-Commit": commit.oid}
            )
        data = self.state.blob(oid)
        headers = {
            "X-Repo-Commit": commit.oid,
            "ETag": f'"{oid}"',
            "Accept-Ranges": "bytes",
            "Last-Modified": formatdate(usegmt=True),
        }
        range_header = self.headers.get("Range")
        if range_header and range_header.startswith("bytes="):  # resumed downloads ask for `bytes=N-`
            start = int(range_header[len("bytes=") :].split("-")[0] or 0)
            headers["Content-Range"] = f"bytes {start}-{len(data) - 1}/{len(data)}"
            return self._send(206, data[start:], "application/octet-stream", headers)
        self._send(200, data, "application/octet-stream", headers)

    def _entries(self, commit: Commit):
        return [
            {"type": "file", "path": p, "size": len(self.state.blob(o)), "oid": o}
            for p, o in sorted(commit.files.items())
        ]

    def _repo_info(self, repo: Repo, revision: str):
        commit = self._revision(repo, revision)
        if commit is None:
            return self._error(404, "RevisionNotFound", f"Revision {revision} not found")
        self._json(
            200,
            {
                "id": repo.repo_id,
                "_id": repo.repo_id,
                "private": repo.private,
                "sha": commit.oid,
                "lastModified": commit.date,
                "siblings": [{"rfilename": p} for p in sorted(commit.files)],
                "tags": [],
                "downloads": 0,
                "likes": 0,
            },
        )

    def _tree(self, repo: Repo, revision: str, sub: str, recursive: bool):
        commit = self._revision(repo, revision)
        if commit is None:
            return self._error(404, "RevisionNotFound", f"Revision {revision} not found")
        prefix = f"{sub.rstrip('/')}/" if sub else ""
        entries, folders = [], set()
        for entry in self._entries(commit):
            if not entry["path"].startswith(prefix):
                continue
            rel = entry["path"][len(prefix) :]
            if recursive or "/" not in rel:
                entries.append(entry)
            if "/" in rel:
                parts = rel.split("/")[:-1] if recursive else rel.split("/")[:1]
                folders.update(prefix + "/".join(parts[: i + 1]) for i in range(len(parts)))
        entries += [
            {"type": "directory", "path": f, "oid": hashlib.sha1(f.encode()).hexdigest()}
            for f in sorted(folders)
        ]
        self._json(200, entries)

    def _paths_info(self, repo: Repo, revision: str, body: bytes):
        commit = self._revision(repo, revision)
        if commit is None:
            return self._error(404, "RevisionNotFound", f"Revision {revision} not found")
        if self.headers.get("Content-Type", "").startswith("application/json"):
            wanted = set(json.loads(body or b"{}").get("paths", []))
        else:  # huggingface_hub sends a form: paths=a&paths=b&expand=...
            wanted = set(parse_qs(body.decode()).get("paths", []))
        self._json(200, [e for e in self._entries(commit) if e["path"] in wanted])

    # Write side -----------------------------------------------------------------------------------------
    def _create_repo(self, payload: dict):
        name, org = payload.get("name"), payload.get("organization")
        repo_type = payload.get("type") or "model"
        if not name or repo_type not in REPO_TYPES.values():
            return self._error(400, None, f"mock hub: bad create request {payload}")
        repo_id = f"{org}/{name}" if org else f"mock-user/{name}"
        prefix = "" if repo_type == "model" else f"{repo_type}s/"
        url = f"{self.server.url}/{prefix}{repo_id}"
        if (
            repo_type,
            repo_id,
        ) in self.state.repos:  # the client reads `url` from the 409 body too (exist_ok)
            message = f"You already created this {repo_type} repo"
            return self._json(409, {"error": message, "url": url}, headers={"X-Error-Message": message})
        private = payload.get("visibility") == "private" or bool(payload.get("private"))
        self.state.repos[(repo_type, repo_id)] = Repo(repo_type, repo_id, private)
        self._json(200, {"url": url, "name": repo_id, "id": repo_id})

    def _preupload(self, repo: Repo, revision: str, payload: dict):
        head = self._revision(repo, revision) if repo.head else None
        files = [
            # Every file goes through the commit body ("regular"): no LFS or Xet storage to stand in for.
            {
                "path": f["path"],
                "uploadMode": "regular",
                "shouldIgnore": False,
                "oid": head.files.get(f["path"]) if head else None,
            }
            for f in payload.get("files", [])
        ]
        self._json(200, {"files": files, "commitOid": head.oid if head else None})

    def _commit(self, repo: Repo, revision: str, body: bytes):
        if unquote(revision) != "main":
            return self._error(400, None, "mock hub: only commits to main are supported")
        title, added, deleted = "", {}, []
        for line in body.splitlines():
            if not line.strip():
                continue
            item = json.loads(line)
            key, value = item.get("key"), item.get("value", {})
            if key == "header":
                title = value.get("summary", "")
            elif key == "file":
                if value.get("encoding") != "base64":
                    return self._error(400, None, f"mock hub: unsupported encoding {value.get('encoding')}")
                added[value["path"]] = base64.b64decode(value["content"])
            elif key in ("deletedFile", "deletedFolder"):
                deleted.append(value["path"] + ("/" if key == "deletedFolder" else ""))
            else:
                return self._error(
                    400, None, f"mock hub: unsupported commit operation {key!r} (LFS is not served)"
                )
        commit = self.state.commit(repo, title, added, deleted)
        prefix = "" if repo.repo_type == "model" else f"{repo.repo_type}s/"
        self._json(
            200,
            {
                "commitUrl": f"{self.server.url}/{prefix}{repo.repo_id}/commit/{commit.oid}",
                "commitOid": commit.oid,
                "pullRequestUrl": None,
                "success": True,
            },
        )

    def _validate_yaml(self, payload: dict):
        """What the Hub's card check needs here: front matter that is valid YAML and a mapping.

        Two clients call it: `ModelCard.validate` (Accept: text/plain, reads the text) and `upload_folder`
        before committing a README.md (reads JSON `errors`/`warnings`); answer each in its format.
        """
        import yaml

        content = payload.get("content", "")
        error = None
        match = re.match(r"^\s*---\r?\n(.*?)\r?\n---", content, re.S)
        if match is None:
            error = "card has no YAML front matter"
        else:
            try:
                meta = yaml.safe_load(match.group(1))
                if not isinstance(meta, dict):
                    error = "YAML metadata must be a mapping"
            except yaml.YAMLError as err:
                error = f"invalid YAML metadata: {err}"
        status = 400 if error else 200
        if self.headers.get("Accept", "") == "text/plain":
            return self._send(status, (error or "").encode(), "text/plain")
        self._json(status, {"errors": [{"message": error}] if error else [], "warnings": []})


class _Server(ThreadingHTTPServer):
    daemon_threads = True  # a stuck client never blocks shutdown
    state: HubState
    url: str


class MockHub:
    """`with MockHub(tmp_dir) as hub:` serves on http://127.0.0.1:<free port> until the block ends.

    `hub.files(repo_id)` -> {path: bytes} at the head commit; `hub.commits(repo_id)` -> commit titles;
    `hub.requests` -> [(method, path), ...].
    """

    def __init__(self, root: str | Path, host: str = "127.0.0.1", port: int = 0):
        self.state = HubState(Path(root))
        self._server = _Server((host, port), _Handler)
        self._server.state = self.state
        self.url = f"http://{host}:{self._server.server_address[1]}"
        self._server.url = self.url
        self._thread: threading.Thread | None = None

    def start(self) -> MockHub:
        self._thread = threading.Thread(
            target=self._server.serve_forever, kwargs={"poll_interval": 0.1}, name="mock-hub", daemon=True
        )
        self._thread.start()
        return self

    def stop(self) -> None:
        self._server.shutdown()
        self._server.server_close()
        if self._thread is not None:
            self._thread.join(timeout=5)

    def __enter__(self) -> MockHub:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    @property
    def requests(self) -> list[tuple[str, str]]:
        with self.state.lock:
            return list(self.state.requests)

    def env(self) -> dict[str, str]:
        """Environment for a client process that should talk to this server (online mode, dummy token)."""
        return {
            "HF_ENDPOINT": self.url,
            "HF_TOKEN": "hf_dummy",
            "HF_HUB_OFFLINE": "0",
            "HF_HUB_DISABLE_XET": "1",
            "HF_HUB_DISABLE_TELEMETRY": "1",
        }

    def _get(self, repo_id: str, repo_type: str = "model") -> Repo:
        repo = self.state.repos.get((repo_type, repo_id))
        if repo is None:
            raise KeyError(f"mock hub has no {repo_type} repo {repo_id!r}; it has {sorted(self.state.repos)}")
        return repo

    def files(self, repo_id: str, repo_type: str = "model") -> dict[str, bytes]:
        with self.state.lock:
            repo = self._get(repo_id, repo_type)
            return {p: self.state.blob(o) for p, o in (repo.head.files.items() if repo.head else [])}

    def commits(self, repo_id: str, repo_type: str = "model") -> list[str]:
        with self.state.lock:
            return [c.title for c in self._get(repo_id, repo_type).commits]


def main() -> None:
    parser = argparse.ArgumentParser(description="Serve a local stand-in for the Hugging Face Hub.")
    parser.add_argument("--root", required=True, help="folder for blobs and mirrored repos")
    parser.add_argument("--port", type=int, default=0)
    parser.add_argument("--seconds", type=float, default=None, help="stop after this long (default: Ctrl-C)")
    args = parser.parse_args()
    hub = MockHub(args.root, port=args.port).start()
    print(
        f"mock hub at {hub.url}; export HF_ENDPOINT={hub.url} HF_TOKEN=hf_dummy HF_HUB_DISABLE_XET=1",
        flush=True,
    )
    try:
        hub._thread.join(args.seconds)
    except KeyboardInterrupt:
        pass
    hub.stop()


if __name__ == "__main__":
    main()
