"""Who may join a run: zenoh user/password authentication of the hub (DESIGN.md "Trust model").

Every run's hub is authenticated unless the user asks for ``--listen-insecure``: the run draws
a fresh user and password, the hub checks them against a dictionary file that lives in a
private temporary folder for the run's lifetime, and every session without them fails at
``zenoh.open``. The run's own nodes get the credentials directly (threads) or through the
environment (node processes: never on the command line, where ``ps`` would show them). An
outside observer on ``--listen`` reads them from ``DIR/access.json``, which only the owner can
read.
"""

from __future__ import annotations

import json
import os
import secrets
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path

__all__ = ["Credentials", "HubAuth", "ENV_USER", "ENV_PASSWORD", "write_access", "read_access"]

ENV_USER = "UAVCOSIM_ZENOH_USER"
ENV_PASSWORD = "UAVCOSIM_ZENOH_PASSWORD"


@dataclass(frozen=True)
class Credentials:
    """A zenoh user and password."""

    user: str
    password: str

    @classmethod
    def generate(cls) -> Credentials:
        return cls(f"uavcosim-{secrets.token_hex(4)}", secrets.token_urlsafe(24))

    @classmethod
    def from_env(cls, env=None) -> Credentials | None:
        env = os.environ if env is None else env
        user, password = env.get(ENV_USER), env.get(ENV_PASSWORD)
        return cls(user, password) if user and password else None

    def to_env(self) -> dict[str, str]:
        return {ENV_USER: self.user, ENV_PASSWORD: self.password}

    def client_config(self) -> dict[str, str]:
        """The value of ``transport/auth/usrpwd`` for a session that joins the hub."""
        return {"user": self.user, "password": self.password}


class HubAuth:
    """The hub's side: the credentials and the dictionary file zenoh checks them against
    (in a private temporary folder, removed by :meth:`close`)."""

    def __init__(self, credentials: Credentials | None = None):
        self.credentials = credentials or Credentials.generate()
        self._folder = tempfile.mkdtemp(prefix="uavcosim-auth-")  # mode 0700
        self.dictionary = Path(self._folder) / "users.txt"
        fd = os.open(self.dictionary, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        with os.fdopen(fd, "w") as f:
            f.write(f"{self.credentials.user}:{self.credentials.password}\n")

    def hub_config(self) -> dict[str, str]:
        """The value of ``transport/auth/usrpwd`` for the hub session."""
        return {**self.credentials.client_config(), "dictionary_file": str(self.dictionary)}

    def close(self) -> None:
        shutil.rmtree(self._folder, ignore_errors=True)


def write_access(path: str | os.PathLike, endpoints: list[str], run_id: str,
                 credentials: Credentials | None) -> Path:
    """``access.json``: what an outside peer needs to join the run (owner-readable only)."""
    path = Path(path)
    doc = {"run_id": run_id, "endpoints": list(endpoints), "authenticated": credentials is not None}
    if credentials is not None:
        doc.update(user=credentials.user, password=credentials.password)
    tmp = path.with_name(f".{path.name}.{secrets.token_hex(4)}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)  # never readable by others
    with os.fdopen(fd, "w") as f:
        f.write(json.dumps(doc, indent=2) + "\n")
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    return path


def read_access(path: str | os.PathLike) -> tuple[list[str], str, Credentials | None]:
    """(endpoints, run id, credentials or None) of an ``access.json``."""
    doc = json.loads(Path(path).read_text())
    creds = Credentials(doc["user"], doc["password"]) if doc.get("authenticated") else None
    return list(doc["endpoints"]), str(doc["run_id"]), creds
