"""Who may speak on a swarm's bus: a CA, a certificate per role, and a zenoh config per role.

``swarm keys init --swarm NAME --agents uav1,uav2,...`` (:func:`keys_init_main`, the library
call is :func:`init_keys`) makes, with the ``cryptography`` package:

- a certificate authority for the swarm (ECDSA P-256 by default, Ed25519 with
  ``--key-type ed25519``; self-signed, ``pathlen:0``, valid ``--days``, default 365);
- a certificate and private key per *role*, signed by that CA. Roles are of four kinds:

  ========  ===================================  ==========================================
  kind      who                                  may put / declare liveliness on
  ========  ===================================  ==========================================
  agent     a UAV's processes (agent daemon,     ``swarm/<s>/<agent>/**`` only
            MAVLink bridge, UWB bridge)
  ground    a ground station (monitor,           ``swarm/<s>/ctl`` and ``swarm/<s>/_$*/**``
            recorder, operator tools)            (the ``_ground``, ``_recorder`` ... slots)
  router    a zenoh router that relays           ``swarm/<s>/**`` (it forwards the others'
            traffic between the others           traffic, after checking it on ingress)
  sim       the simulated vehicles of            ``swarm/<s>/*/uwb`` and
            ``swarm up`` (one process acting     ``swarm/<s>/_ground/**``
            as every UAV's UWB tag)
  ========  ===================================  ==========================================

  Every role may subscribe to, and watch the liveliness of, all of ``swarm/<s>/**``.
  The certificate's subject CN is the role name; its SAN holds DNS:<name>, DNS:localhost,
  IP:127.0.0.1 (so loopback TLS passes name verification) and any ``--san NAME=HOST``;
  key usage digitalSignature, extended key usage serverAuth + clientAuth (every zenoh node
  may both listen and connect). Private keys are PKCS#8 PEM, unencrypted (zenoh cannot
  read encrypted keys), written with mode 0600.
- a zenoh JSON5 config per role that carries TLS with mutual authentication and the
  swarm's access control list (ACL).

Output layout (``--out DIR``, default ``keys/<swarm>``)::

    DIR/manifest.json          swarm, roles (name -> kind), validity, SHA-256 fingerprints
    DIR/ca/ca.pem              the CA certificate (public; every role trusts it)
    DIR/ca/ca.key              the CA private key (0600) -- keep it off the vehicles
    DIR/roles/<name>/cert.pem  the role's certificate (CN = name)
    DIR/roles/<name>/key.pem   the role's private key (0600)
    DIR/roles/<name>/zenoh.json5  the role's zenoh config (paths inside are absolute)

Transport security
------------------
Each role config sets ``transport.link.protocols = ["tls"]``: the node neither accepts nor
opens anything but TLS, so a plain ``tcp/`` endpoint given by mistake fails loudly instead
of opening an unauthenticated hole. ``transport.link.tls`` holds ``root_ca_certificate``
(our CA only, not the WebPKI roots), ``listen_certificate``/``listen_private_key`` and
``connect_certificate``/``connect_private_key`` (the same role certificate: a zenoh node is
TLS server when it accepts and TLS client when it connects), ``enable_mtls = true`` (a
listener demands a client certificate chaining to our CA) and
``verify_name_on_connect = true`` (the server's certificate must name the host dialled:
hence the SAN entries above). A session without a certificate, or with one from another CA,
fails the TLS handshake and never gets a transport. Multicast scouting is off (it would
advertise, and it cannot be authenticated); gossip stays on so peers can learn each
other's TLS locators through a common node.

Access control: what zenoh 1.10 enforces, and where
---------------------------------------------------
zenoh's ACL (``access_control``) is an interceptor installed by the *receiving and sending
node* on each unicast transport (router, peer and client modes alike). The subject of a
transport is looked up once, when it opens, from the peer's authenticated identity: with
mTLS that is the CN of the certificate the remote presented (``cert_common_names``). The
message types it filters are ``put``, ``delete``, ``declare_subscriber``, ``query``,
``declare_queryable``, ``reply``, ``liveliness_token``, ``declare_liveliness_subscriber`` and
``liveliness_query``; ``flows`` are ``ingress`` (messages arriving from that remote) and
``egress`` (messages this node sends to it). A rule key expression matches a message only
if it *includes* the message's key (``swarm/s/uav1/**`` includes ``swarm/s/uav1/pose``; a
subscriber on ``swarm/s/**`` is not included in ``swarm/s/uav1/**``). Priority: explicit
deny > explicit allow > ``default_permission``. With ``default_permission = "deny"`` zenoh
installs both the ingress and the egress interceptor, so we grant, per role, ingress rights
as in the table above and, to every member, egress of everything under ``swarm/<s>/**``
(a node may send members what they subscribed to; it sends nothing to a transport whose CN
is not a member). A transport whose CN names no role (which mutual TLS already prevents)
would match no subject and get the default: deny.

The check happens at the *receiver of a transport*, so it protects exactly the nodes that
run it: an attacker holding uav2's certificate that connects straight to a node has its
puts on ``swarm/<s>/uav1/**`` dropped by that node before routing. Hence:

- **Peer mesh** (``swarm up`` on one machine): every process is a peer. Each role config
  makes its peer listen on an ephemeral loopback TLS port (``tls/127.0.0.1:0``, replaced by
  ``--listen``), so peers that connect to one common node learn each other's locators by
  gossip and open direct TLS transports to each other. This matters: zenoh 1.10 peers in
  ``peer_to_peer`` routing do not relay between peers (measured: a peer that does not
  listen hears only the node it connected to), so in a mesh what a peer receives comes
  straight from its author, and every receiver checks the author's CN itself. That is why
  every role config carries the same, whole-swarm ACL.
- **Star through a router** (several hosts): the router-role node listens, every other
  session is a zenoh *client* of it (``--mode client``; peers that do not listen get no
  routing from a router in zenoh 1.10, measured). The router checks each client on
  ingress and then forwards; receivers see the *router's* CN on their transport, which is
  why the router kind may put on the whole ``swarm/<s>/**``: trust in a relay is trust in
  its ingress check. Peers (listening) attached to a router also work: they mesh directly.
- A client attached to an *agent* peer would have the others' traffic relayed to it under
  the agent's CN, and would reject it: attach clients to a router-role node.
- On several hosts with a mesh, each peer must listen on an address the others can reach
  and its certificate must name that address (``--san uav1=10.0.0.11``), because
  ``verify_name_on_connect`` checks the dialled host against the SAN.

Both topologies, every refusal and every grant above are exercised for real (TLS zenoh
sessions on 127.0.0.1) by ``tests/integration/test_secure_bus.py``. Ed25519 certificates
(``--key-type ed25519``) are accepted by zenoh 1.10's rustls too (tested); P-256 stays the
default for the widest support (zenoh-pico with mbedTLS).

Limitations (zenoh 1.10 ACL)
----------------------------
- The ACL binds a key to the transport's CN, not to the payload: a message's ``agent`` /
  ``issuer`` field is not checked by zenoh. A receiver that cares should compare it with
  the key's agent (:func:`swarm.keys.parse_key`).
- It cannot say "only the owner may subscribe to its cmd": every member may read every key
  of the swarm (the brief's "subscribe widely"). Confidentiality is against non-members only
  (TLS, and no egress to non-members).
- Queries and queryables are not granted (fovswarm does not use them); liveliness queries
  and liveliness subscribers are.
- A compromised *router* certificate may forge anything (relays are trusted); a
  compromised agent certificate may forge only that agent's keys.
- The ACL is fixed at session open (zenoh does not reload it): adding a role means
  re-running ``swarm keys init --force`` and restarting the nodes.
"""

from __future__ import annotations

import argparse
import datetime as dt
import ipaddress
import json
import logging
import os
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Final

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec, ed25519
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from swarm.errors import SwarmError
from swarm.keys import PREFIX, ctl_key, swarm_glob, validate_id

if TYPE_CHECKING:
    from swarm.bus import BusOptions

__all__ = [
    "GROUND_NAME",
    "KINDS",
    "KeySet",
    "KeysExistError",
    "RoleFiles",
    "SecurityError",
    "acl_config",
    "init_keys",
    "keys_init_main",
    "load_keyset",
    "role_config_path",
    "secure_bus_options",
    "zenoh_config",
]

_log = logging.getLogger(__name__)

KINDS: Final[tuple[str, ...]] = ("agent", "ground", "router", "sim")

#: The agent-id slot used by ground processes' liveliness keys (keys.process_alive_key).
GROUND_NAME: Final[str] = "_ground"
#: Key slots starting with this belong to ground processes; role names may not start so.
GROUND_PREFIX: Final[str] = "_"

MANIFEST: Final[str] = "manifest.json"
CA_DIR: Final[str] = "ca"
ROLES_DIR: Final[str] = "roles"
CERT_FILE: Final[str] = "cert.pem"
KEY_FILE: Final[str] = "key.pem"
CONFIG_FILE: Final[str] = "zenoh.json5"
MANIFEST_VERSION: Final[int] = 1
#: Listen endpoint written into peer configs when none is given (see zenoh_config).
PEER_LISTEN_DEFAULT: Final[str] = "tls/127.0.0.1:0"
#: Key algorithms: ECDSA P-256 (default: widest support, zenoh-pico/mbedTLS included) or
#: Ed25519 (accepted by zenoh 1.10's rustls, checked by the integration tests).
KEY_TYPES: Final[tuple[str, ...]] = ("p256", "ed25519")

# Messages a member may receive the right to, per zenoh 1.10's AclMessage names.
_PUB: Final[tuple[str, ...]] = ("put", "delete")
_READ: Final[tuple[str, ...]] = (
    "declare_subscriber",
    "declare_liveliness_subscriber",
    "liveliness_query",
)
_ALL_MESSAGES: Final[tuple[str, ...]] = (
    "put",
    "delete",
    "declare_subscriber",
    "query",
    "reply",
    "declare_queryable",
    "liveliness_token",
    "liveliness_query",
    "declare_liveliness_subscriber",
)


class SecurityError(SwarmError, ValueError):
    """A key set request or a key directory is wrong (the message names what and where)."""


class KeysExistError(SecurityError, FileExistsError):
    """The output directory already holds a key set and ``force`` was not given."""


@dataclass(frozen=True, slots=True)
class RoleFiles:
    """One role's files: certificate, private key (0600) and zenoh config (absolute paths)."""

    name: str
    kind: str
    cert_path: Path
    key_path: Path
    config_path: Path


@dataclass(frozen=True, slots=True)
class KeySet:
    """A swarm's key directory, as :func:`init_keys` writes and :func:`load_keyset` reads it."""

    out_dir: Path
    swarm: str
    ca_cert_path: Path
    ca_key_path: Path
    manifest_path: Path
    roles: Mapping[str, RoleFiles]
    not_after: dt.datetime

    def role(self, name: str) -> RoleFiles:
        """The files of role ``name``; SecurityError naming the known roles if absent."""
        try:
            return self.roles[name]
        except KeyError:
            known = ", ".join(sorted(self.roles)) or "none"
            raise SecurityError(
                f"role {name!r} is not in the key set {self.out_dir} (roles: {known})"
            ) from None


# --------------------------------------------------------------------------- ACL


def _rule(rule_id: str, messages: Sequence[str], flows: Sequence[str], keys: Sequence[str]) -> dict:
    return {
        "id": rule_id,
        "permission": "allow",
        "flows": list(flows),
        "messages": list(messages),
        "key_exprs": list(keys),
    }


def _role_put_keys(swarm: str, name: str, kind: str) -> list[str]:
    """Key expressions a role may put/delete on and declare liveliness tokens on."""
    base = f"{PREFIX}/{swarm}"
    ground_space = f"{base}/{GROUND_NAME}/**"
    if kind == "agent":
        return [f"{base}/{name}/**"]
    if kind == "ground":
        # Every "_name" slot: _ground/alive/<role> (keys.process_alive_key) and the
        # recorder's own _recorder/alive. Role names may not start with "_", so no agent
        # can own such a slot.
        return [ctl_key(swarm), f"{base}/{GROUND_PREFIX}$*/**"]
    if kind == "router":
        return [swarm_glob(swarm)]
    if kind == "sim":
        return [f"{base}/*/uwb", ground_space]
    raise SecurityError(
        f"role {name!r}: unknown kind {kind!r} (expected one of {', '.join(KINDS)})"
    )


def acl_config(swarm: str, roles: Mapping[str, str]) -> dict[str, Any]:
    """The ``access_control`` section shared by every role of one swarm.

    Args:
        swarm: the swarm id (zenoh-safe).
        roles: role name -> kind ("agent", "ground", "router", "sim"); the names are the CNs.

    Returns:
        A JSON-able dict: ``enabled``, ``default_permission = "deny"``, ``rules``,
        ``subjects`` (one per role, matched by ``cert_common_names``) and ``policies``:
        ingress read rights on ``swarm/<s>/**`` and egress of all of it to every member;
        ingress put/delete/liveliness_token on the role's own keys
        (:func:`_role_put_keys`).

    Raises:
        InvalidIdError: a swarm or role name is not zenoh-safe.
        SecurityError: unknown kind, or no role.
    """
    validate_id(swarm, "swarm id")
    if not roles:
        raise SecurityError("acl_config: at least one role is needed")
    everything = swarm_glob(swarm)
    rules = [
        _rule("member-read", _READ, ["ingress"], [everything]),
        _rule("member-egress", _ALL_MESSAGES, ["egress"], [everything]),
    ]
    subjects = []
    policies = []
    for name, kind in roles.items():
        validate_id(name, "role name")
        put_keys = _role_put_keys(swarm, name, kind)
        rule_id = f"write-{name}"
        rules.append(_rule(rule_id, (*_PUB, "liveliness_token"), ["ingress"], put_keys))
        subject_id = f"cn-{name}"
        subjects.append({"id": subject_id, "cert_common_names": [name]})
        policies.append(
            {
                "id": f"policy-{name}",
                "rules": ["member-read", "member-egress", rule_id],
                "subjects": [subject_id],
            }
        )
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


def zenoh_config(
    *,
    swarm: str,
    role: RoleFiles,
    ca_cert_path: Path,
    roles: Mapping[str, str],
    connect: Sequence[str] = (),
    listen: Sequence[str] = (),
) -> dict[str, Any]:
    """The zenoh config (as a dict) of one role: TLS-only, mTLS, the swarm's ACL.

    ``mode`` is "router" for the router kind, else "peer". ``connect``/``listen`` endpoints
    (``tls/HOST:PORT``) are written in when given; otherwise the launcher passes them
    (BusOptions) at open time. Raises SecurityError for a non-TLS endpoint.
    """
    for endpoint in (*connect, *listen):
        _check_tls_endpoint(endpoint, "zenoh_config")
    config: dict[str, Any] = {
        "mode": "router" if role.kind == "router" else "peer",
        "scouting": {
            "multicast": {"enabled": False},
            "gossip": {"enabled": True},
        },
        "transport": {
            "link": {
                "protocols": ["tls"],
                "tls": {
                    "root_ca_certificate": str(ca_cert_path),
                    "listen_certificate": str(role.cert_path),
                    "listen_private_key": str(role.key_path),
                    "connect_certificate": str(role.cert_path),
                    "connect_private_key": str(role.key_path),
                    "enable_mtls": True,
                    "verify_name_on_connect": True,
                    "close_link_on_expiration": True,
                },
            },
        },
        "access_control": acl_config(swarm, roles),
    }
    # Always explicit: zenoh's defaults (tcp/[::]:0 for a peer, tcp/[::]:7447 for a router)
    # are not TLS, and with the TLS-only whitelist the session would refuse to open. A peer
    # listens on an ephemeral loopback TLS port so that peers which meet through a common
    # node (gossip) can connect to each other directly: zenoh peers do not relay between
    # peers, so a peer that does not listen hears only the node it connected to.
    if not listen and role.kind != "router":
        listen = (PEER_LISTEN_DEFAULT,)
    config["connect"] = {"endpoints": list(connect)}
    config["listen"] = {"endpoints": list(listen)}
    return config


def _check_tls_endpoint(endpoint: str, where: str) -> str:
    if not isinstance(endpoint, str) or not endpoint.startswith("tls/"):
        raise SecurityError(
            f"{where}: endpoint {endpoint!r} is not a TLS endpoint (expected 'tls/HOST:PORT'); "
            "a secure swarm accepts and opens TLS only"
        )
    return endpoint


# --------------------------------------------------------------------------- certificates


def _name(common_name: str, kind: str) -> x509.Name:
    return x509.Name(
        [
            x509.NameAttribute(NameOID.ORGANIZATION_NAME, "fovswarm"),
            x509.NameAttribute(NameOID.ORGANIZATIONAL_UNIT_NAME, kind),
            x509.NameAttribute(NameOID.COMMON_NAME, common_name),
        ]
    )


def _san_entry(host: str, where: str) -> x509.GeneralName:
    try:
        return x509.IPAddress(ipaddress.ip_address(host))
    except ValueError:
        pass
    labels = host.split(".")
    if (
        not host
        or len(host) > 253
        or not all(
            label and len(label) <= 63 and label.replace("-", "").isalnum() and label.isascii()
            for label in labels
        )
    ):
        raise SecurityError(f"{where}: {host!r} is neither an IP address nor a DNS name")
    return x509.DNSName(host.lower())


PrivateKey = ec.EllipticCurvePrivateKey | ed25519.Ed25519PrivateKey


def _new_key(key_type: str) -> PrivateKey:
    if key_type == "p256":
        return ec.generate_private_key(ec.SECP256R1())
    if key_type == "ed25519":
        return ed25519.Ed25519PrivateKey.generate()
    raise SecurityError(f"key type {key_type!r}: expected one of {', '.join(KEY_TYPES)}")


def _hash_for(key: PrivateKey) -> hashes.HashAlgorithm | None:
    # Ed25519 signs the message itself (no separate digest); ECDSA with SHA-256.
    return None if isinstance(key, ed25519.Ed25519PrivateKey) else hashes.SHA256()


def _make_ca(
    swarm: str, now: dt.datetime, days: int, key_type: str
) -> tuple[PrivateKey, x509.Certificate]:
    key = _new_key(key_type)
    name = _name(f"fovswarm {swarm} CA", "ca")
    ski = x509.SubjectKeyIdentifier.from_public_key(key.public_key())
    cert = (
        x509.CertificateBuilder()
        .subject_name(name)
        .issuer_name(name)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - dt.timedelta(minutes=5))
        .not_valid_after(now + dt.timedelta(days=days))
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(
            x509.KeyUsage(
                digital_signature=True,
                content_commitment=False,
                key_encipherment=False,
                data_encipherment=False,
                key_agreement=False,
                key_cert_sign=True,
                crl_sign=True,
                encipher_only=False,
                decipher_only=False,
            ),
            critical=True,
        )
        .add_extension(ski, critical=False)
        .sign(key, _hash_for(key))
    )
    return key, cert


def _make_leaf(
    name: str,
    kind: str,
    *,
    hosts: Sequence[str],
    ca_key: PrivateKey,
    ca_cert: x509.Certificate,
    now: dt.datetime,
    days: int,
    key_type: str,
) -> tuple[PrivateKey, x509.Certificate]:
    key = _new_key(key_type)
    sans: list[x509.GeneralName] = []
    for host in (name, "localhost", "127.0.0.1", *hosts):
        entry = _san_entry(host, f"role {name!r} SAN")
        if entry not in sans:
            sans.append(entry)
    ca_ski = ca_cert.extensions.get_extension_for_class(x509.SubjectKeyIdentifier).value
    cert = (
        x509.CertificateBuilder()
        .subject_name(_name(name, kind))
        .issuer_name(ca_cert.subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - dt.timedelta(minutes=5))
        .not_valid_after(min(now + dt.timedelta(days=days), ca_cert.not_valid_after_utc))
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(
            x509.KeyUsage(
                digital_signature=True,
                content_commitment=False,
                key_encipherment=False,
                data_encipherment=False,
                key_agreement=False,
                key_cert_sign=False,
                crl_sign=False,
                encipher_only=False,
                decipher_only=False,
            ),
            critical=True,
        )
        .add_extension(
            x509.ExtendedKeyUsage(
                [ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]
            ),
            critical=False,
        )
        .add_extension(x509.SubjectAlternativeName(sans), critical=False)
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
        .add_extension(
            x509.AuthorityKeyIdentifier.from_issuer_subject_key_identifier(ca_ski), critical=False
        )
        .sign(ca_key, _hash_for(ca_key))
    )
    return key, cert


def _key_pem(key: PrivateKey) -> bytes:
    return key.private_bytes(
        serialization.Encoding.PEM,
        serialization.PrivateFormat.PKCS8,
        serialization.NoEncryption(),
    )


def _cert_pem(cert: x509.Certificate) -> bytes:
    return cert.public_bytes(serialization.Encoding.PEM)


def _fingerprint(cert: x509.Certificate) -> str:
    return cert.fingerprint(hashes.SHA256()).hex(":")


def _write(path: Path, data: bytes, mode: int) -> None:
    """Write ``data`` to ``path`` with ``mode`` from the first byte (no umask window)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    if tmp.exists():
        tmp.unlink()
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, mode)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    os.chmod(tmp, mode)  # O_CREAT's mode is masked by the umask; a key must be 0600 exactly
    os.replace(tmp, path)


# --------------------------------------------------------------------------- key set


def _parse_roles(
    agents: Sequence[str], grounds: Sequence[str], routers: Sequence[str], sims: Sequence[str]
) -> dict[str, str]:
    roles: dict[str, str] = {}
    for kind, names in (("agent", agents), ("ground", grounds), ("router", routers), ("sim", sims)):
        if isinstance(names, str):
            raise SecurityError(f"{kind} names must be a sequence of ids, got the string {names!r}")
        for name in names:
            validate_id(name, f"{kind} name")
            if name.startswith(GROUND_PREFIX):
                raise SecurityError(
                    f"{kind} name {name!r}: names starting with {GROUND_PREFIX!r} are "
                    "reserved for ground processes' keys (e.g. _ground/alive/recorder)"
                )
            if name in roles:
                raise SecurityError(
                    f"role name {name!r} is given twice (as {roles[name]} and as {kind}): "
                    "each certificate CN must name exactly one role"
                )
            roles[name] = kind
    if not any(kind == "agent" for kind in roles.values()):
        raise SecurityError("at least one agent is needed (--agents uav1,uav2,...)")
    return roles


def init_keys(
    out_dir: str | os.PathLike[str],
    *,
    swarm: str,
    agents: Sequence[str],
    grounds: Sequence[str] = ("ground",),
    routers: Sequence[str] = ("router",),
    sims: Sequence[str] = (),
    days: int = 365,
    force: bool = False,
    hosts: Mapping[str, Sequence[str]] | None = None,
    connect: Sequence[str] = (),
    key_type: str = "p256",
) -> KeySet:
    """Make a swarm's CA, role certificates/keys and role zenoh configs under ``out_dir``.

    Args:
        out_dir: directory to write (created; layout in the module docstring).
        swarm: swarm id; the ACL covers ``swarm/<swarm>/**``.
        agents, grounds, routers, sims: role names per kind (each a certificate CN).
        days: validity of the CA and the certificates, in days (1..3650).
        force: replace an existing key set (a new CA: old certificates stop working).
        hosts: extra SAN entries per role name (DNS names or IPs the role is reached at).
        connect: ``tls/HOST:PORT`` endpoints written into every non-router config's
            ``connect`` and every router config's ``listen`` (optional; the launcher may
            pass endpoints at open time instead).
        key_type: "p256" (ECDSA P-256, default) or "ed25519".

    Returns:
        The :class:`KeySet` written.

    Raises:
        KeysExistError: ``out_dir`` already holds a key set and ``force`` is False.
        SecurityError / InvalidIdError: bad names, kinds, days, hosts or endpoints.
    """
    roles = _check_key_args(swarm, days, (agents, grounds, routers, sims), hosts=hosts,
                            connect=connect, key_type=key_type)
    hosts = dict(hosts or {})
    out = _prepare_out_dir(out_dir, force)
    now = dt.datetime.now(dt.UTC).replace(microsecond=0)
    ca_key, ca_cert = _make_ca(swarm, now, days, key_type)
    ca_cert_path = out / CA_DIR / "ca.pem"
    ca_key_path = out / CA_DIR / "ca.key"
    out.mkdir(parents=True, exist_ok=True)
    os.chmod(out, 0o700)
    _write(ca_key_path, _key_pem(ca_key), 0o600)
    _write(ca_cert_path, _cert_pem(ca_cert), 0o644)

    files: dict[str, RoleFiles] = {}
    fingerprints: dict[str, str] = {}
    for name, kind in roles.items():
        role_dir = out / ROLES_DIR / name
        files[name] = RoleFiles(name=name, kind=kind, cert_path=role_dir / CERT_FILE,
                                key_path=role_dir / KEY_FILE, config_path=role_dir / CONFIG_FILE)
        key, cert = _make_leaf(name, kind, hosts=tuple(hosts.get(name, ())), ca_key=ca_key,
                               ca_cert=ca_cert, now=now, days=days, key_type=key_type)
        _write(files[name].key_path, _key_pem(key), 0o600)
        _write(files[name].cert_path, _cert_pem(cert), 0o644)
        fingerprints[name] = _fingerprint(cert)
    for role_files in files.values():
        _write_role_config(role_files, swarm=swarm, ca_cert_path=ca_cert_path, roles=roles,
                           connect=connect)

    manifest = {
        "version": MANIFEST_VERSION,
        "swarm": swarm,
        "created_utc": now.isoformat(),
        "not_after_utc": ca_cert.not_valid_after_utc.isoformat(),
        "key_type": key_type,
        "ca": {"cert": str(ca_cert_path.relative_to(out)), "sha256": _fingerprint(ca_cert)},
        "roles": {
            name: {
                "kind": rf.kind,
                "cert": str(rf.cert_path.relative_to(out)),
                "key": str(rf.key_path.relative_to(out)),
                "config": str(rf.config_path.relative_to(out)),
                "sha256": fingerprints[name],
            }
            for name, rf in files.items()
        },
    }
    manifest_path = out / MANIFEST
    _write(manifest_path, (json.dumps(manifest, indent=2) + "\n").encode(), 0o644)
    _log.info("wrote key set for swarm %s (%d roles) to %s", swarm, len(files), out)
    return KeySet(
        out_dir=out,
        swarm=swarm,
        ca_cert_path=ca_cert_path,
        ca_key_path=ca_key_path,
        manifest_path=manifest_path,
        roles=files,
        not_after=ca_cert.not_valid_after_utc,
    )


def _check_key_args(swarm: str, days: int, names: tuple[Sequence[str], ...], *,
                    hosts: Mapping[str, Sequence[str]] | None, connect: Sequence[str],
                    key_type: str) -> dict[str, str]:
    """:func:`init_keys`'s arguments checked before anything is written; the roles
    (name -> kind) from ``names`` = (agents, grounds, routers, sims)."""
    validate_id(swarm, "swarm id")
    if isinstance(days, bool) or not isinstance(days, int) or not 1 <= days <= 3650:
        raise SecurityError(f"days must be an integer in 1..3650, got {days!r}")
    roles = _parse_roles(*names)
    for name, extra in (hosts or {}).items():
        if name not in roles:
            raise SecurityError(f"--san {name}=...: {name!r} is not a role ({', '.join(roles)})")
        for host in extra:
            _san_entry(host, f"role {name!r} SAN")  # refuse before anything is written
    for endpoint in connect:
        _check_tls_endpoint(endpoint, "connect")
    if key_type not in KEY_TYPES:
        raise SecurityError(f"key type {key_type!r}: expected one of {', '.join(KEY_TYPES)}")
    return roles


def _prepare_out_dir(out_dir: str | os.PathLike[str], force: bool) -> Path:
    """The resolved output directory, cleared of an old key set with ``force``
    (KeysExistError without)."""
    out = Path(out_dir).expanduser().resolve()
    existing = [p for p in (out / MANIFEST, out / CA_DIR, out / ROLES_DIR) if p.exists()]
    if existing and not force:
        raise KeysExistError(
            f"{out} already holds a key set ({', '.join(p.name for p in existing)}): "
            "use --force to replace it (a new CA: every old certificate stops working)"
        )
    if out.exists() and not out.is_dir():
        raise SecurityError(f"output {out} exists and is not a directory")
    if force:
        _remove_old(out)
    return out


def _write_role_config(role_files: RoleFiles, *, swarm: str, ca_cert_path: Path,
                       roles: Mapping[str, str], connect: Sequence[str]) -> None:
    """The role's zenoh config: ``connect`` endpoints as a router's listen, else its own."""
    is_router = role_files.kind == "router"
    config = zenoh_config(
        swarm=swarm,
        role=role_files,
        ca_cert_path=ca_cert_path,
        roles=roles,
        connect=() if is_router else connect,
        listen=connect if is_router else (),
    )
    header = (
        f"// zenoh config of role {role_files.name!r} ({role_files.kind}) in swarm {swarm!r}.\n"
        "// Written by `swarm keys init`; TLS-only, mutual TLS, access control (see\n"
        "// swarm/security.py). Endpoints come from the launcher unless set here.\n"
    )
    _write(role_files.config_path, (header + json.dumps(config, indent=2) + "\n").encode(), 0o644)


def _remove_old(out: Path) -> None:
    """Delete the files a previous :func:`init_keys` wrote (and nothing else)."""
    manifest_path = out / MANIFEST
    for sub in (out / CA_DIR, out / ROLES_DIR):
        if not sub.exists():
            continue
        for path in sorted(sub.rglob("*"), key=lambda p: len(p.parts), reverse=True):
            if path.is_dir():
                path.rmdir()
            else:
                path.unlink()
        sub.rmdir()
    manifest_path.unlink(missing_ok=True)


def load_keyset(keys_dir: str | os.PathLike[str]) -> KeySet:
    """Read a key directory written by :func:`init_keys` back into a :class:`KeySet`.

    Raises SecurityError naming the file when the manifest is missing or malformed, or a
    file it lists is absent.
    """
    out = Path(keys_dir).expanduser().resolve()
    manifest_path = out / MANIFEST
    try:
        manifest = json.loads(manifest_path.read_text())
    except FileNotFoundError:
        raise SecurityError(
            f"{manifest_path}: no key set here (run `swarm keys init --out {out} ...`)"
        ) from None
    except (OSError, ValueError) as exc:
        raise SecurityError(f"{manifest_path}: unreadable manifest: {exc}") from exc
    try:
        if manifest["version"] != MANIFEST_VERSION:
            raise SecurityError(
                f"{manifest_path}: manifest version {manifest['version']!r}, "
                f"expected {MANIFEST_VERSION}"
            )
        swarm = validate_id(manifest["swarm"], f"{manifest_path}: swarm")
        roles = {
            name: RoleFiles(
                name=validate_id(name, f"{manifest_path}: role name"),
                kind=entry["kind"],
                cert_path=out / entry["cert"],
                key_path=out / entry["key"],
                config_path=out / entry["config"],
            )
            for name, entry in manifest["roles"].items()
        }
        ca_cert_path = out / manifest["ca"]["cert"]
        not_after = dt.datetime.fromisoformat(manifest["not_after_utc"])
    except (KeyError, TypeError, AttributeError) as exc:
        raise SecurityError(f"{manifest_path}: malformed manifest (missing {exc})") from exc
    listed = [ca_cert_path]
    for r in roles.values():
        listed += [r.cert_path, r.key_path, r.config_path]
    for path in listed:
        if not path.is_file():
            raise SecurityError(f"{manifest_path}: listed file {path} is missing")
    return KeySet(
        out_dir=out,
        swarm=swarm,
        ca_cert_path=ca_cert_path,
        ca_key_path=out / CA_DIR / "ca.key",
        manifest_path=manifest_path,
        roles=roles,
        not_after=not_after,
    )


def role_config_path(keys_dir: str | os.PathLike[str], role: str) -> Path:
    """Absolute path of ``role``'s zenoh config in a key directory (SecurityError if absent)."""
    return load_keyset(keys_dir).role(role).config_path


def secure_bus_options(
    keys_dir: str | os.PathLike[str],
    role: str,
    *,
    listen: Sequence[str] = (),
    connect: Sequence[str] = (),
    overrides: Sequence[str] = (),
) -> BusOptions:
    """BusOptions for a process acting as ``role`` of the key set in ``keys_dir``.

    ``config_file`` is the role's zenoh config (TLS, mTLS, ACL); mode is "router" for a
    router role and "peer" otherwise; multicast scouting is off. ``listen``/``connect``
    must be ``tls/HOST:PORT`` endpoints (a loopback swarm: ``tls/127.0.0.1:PORT``; the
    certificates carry IP:127.0.0.1 and DNS:localhost). ``overrides`` pass through as
    ``--cfg KEY:VALUE`` strings.

    Raises:
        SecurityError: unknown role, missing key set, or a non-TLS endpoint.
    """
    from swarm.bus import BusOptions  # bus imports zenoh; keep `swarm keys init` free of it

    files = load_keyset(keys_dir).role(role)
    for endpoint in (*listen, *connect):
        _check_tls_endpoint(endpoint, f"secure_bus_options({role!r})")
    return BusOptions(
        mode="router" if files.kind == "router" else "peer",
        listen=tuple(listen),
        connect=tuple(connect),
        multicast=False,
        config_file=str(files.config_path),
        overrides=tuple(overrides),
    )


# --------------------------------------------------------------------------- CLI


def _names(text: str) -> list[str]:
    return [part.strip() for part in text.split(",") if part.strip()]


def _parse_hosts(values: Sequence[str]) -> dict[str, list[str]]:
    hosts: dict[str, list[str]] = {}
    for value in values:
        name, sep, host = value.partition("=")
        if not sep or not name or not host:
            raise SecurityError(f"--san {value!r}: expected NAME=HOST (e.g. uav1=10.0.0.11)")
        hosts.setdefault(name.strip(), []).extend(_names(host))
    return hosts


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="swarm keys init",
        description="Make a CA, a certificate per agent/ground station/router and a zenoh "
        "config per role (TLS with mutual authentication and access control).",
    )
    parser.add_argument("--swarm", required=True, help="swarm id (the ACL covers swarm/<id>/**)")
    parser.add_argument("--agents", required=True, help="comma-separated agent ids: uav1,uav2,...")
    parser.add_argument("--ground", default="ground", help="ground station names (default: ground)")
    parser.add_argument(
        "--routers",
        default="router",
        help="zenoh router names; routers relay, so they may forward any swarm key "
        "(default: router; '' for none)",
    )
    parser.add_argument(
        "--sim",
        default="",
        help="simulator names (may put every agent's uwb: for `swarm up` only; default: none)",
    )
    parser.add_argument("--out", default=None, help="output directory (default: keys/<swarm>)")
    parser.add_argument("--days", type=int, default=365, help="validity in days (default 365)")
    parser.add_argument(
        "--san",
        action="append",
        default=[],
        metavar="NAME=HOST[,HOST]",
        help="extra DNS name or IP in a role's certificate (repeatable)",
    )
    parser.add_argument(
        "--connect",
        action="append",
        default=[],
        metavar="tls/HOST:PORT",
        help="router endpoint baked into the configs (routers listen on it; repeatable)",
    )
    parser.add_argument(
        "--key-type",
        choices=KEY_TYPES,
        default="p256",
        help="p256 (ECDSA P-256, default) or ed25519",
    )
    parser.add_argument("--force", action="store_true", help="replace an existing key set")
    parser.add_argument("--json", action="store_true", help="print the manifest as JSON")
    return parser


def keys_init_main(argv: Sequence[str] | None = None) -> int:
    """``swarm keys init``: write a key set; 0 on success, 1 on a refused/bad request."""
    args = _parser().parse_args(argv)
    out = args.out if args.out is not None else os.path.join("keys", args.swarm)
    try:
        keyset = init_keys(
            out,
            swarm=args.swarm,
            agents=_names(args.agents),
            grounds=_names(args.ground),
            routers=_names(args.routers),
            sims=_names(args.sim),
            days=args.days,
            force=args.force,
            hosts=_parse_hosts(args.san),
            connect=args.connect,
            key_type=args.key_type,
        )
    except ValueError as exc:  # SecurityError, InvalidIdError
        print(f"swarm keys init: {exc}", file=sys.stderr)
        return 1
    if args.json:
        print(keyset.manifest_path.read_text(), end="")
    else:
        print(f"key set for swarm {keyset.swarm!r} in {keyset.out_dir}")
        print(f"  CA         {keyset.ca_cert_path}  (key {keyset.ca_key_path}: keep it offline)")
        for rf in keyset.roles.values():
            print(f"  {rf.kind:<6} {rf.name:<12} {rf.config_path}")
        print(f"valid until {keyset.not_after.isoformat()}")
    return 0
