"""`swarm keys init`: certificates, keys, configs and refusals (no network)."""

from __future__ import annotations

import datetime as dt
import ipaddress
import json
import os
import stat
from pathlib import Path

import pytest
import zenoh
from cryptography import x509
from cryptography.hazmat.primitives import hashes
from cryptography.hazmat.primitives.asymmetric import ec, ed25519
from cryptography.x509 import verification
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from swarm.keys import InvalidIdError
from swarm.security import (
    KeySet,
    KeysExistError,
    SecurityError,
    acl_config,
    init_keys,
    keys_init_main,
    load_keyset,
    role_config_path,
    secure_bus_options,
)

SWARM = "alpha"
AGENTS = ("uav1", "uav2")


@pytest.fixture
def ks(tmp_path: Path) -> KeySet:
    return init_keys(tmp_path / "keys", swarm=SWARM, agents=AGENTS, sims=("sim",), days=30,
                     hosts={"uav1": ["uav1.local", "10.0.0.11"]})


def _cert(path: Path) -> x509.Certificate:
    return x509.load_pem_x509_certificate(path.read_bytes())


def _mode(path: Path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


def test_layout_and_manifest(ks: KeySet) -> None:
    out = ks.out_dir
    assert (out / "ca" / "ca.pem").is_file() and (out / "ca" / "ca.key").is_file()
    assert sorted(p.name for p in (out / "roles").iterdir()) == [
        "ground", "router", "sim", "uav1", "uav2"]
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["swarm"] == SWARM
    assert {n: r["kind"] for n, r in manifest["roles"].items()} == {
        "uav1": "agent", "uav2": "agent", "ground": "ground", "router": "router", "sim": "sim"}
    for name, entry in manifest["roles"].items():
        fp = _cert(out / entry["cert"]).fingerprint(hashes.SHA256()).hex(":")
        assert entry["sha256"] == fp, name


def test_private_keys_are_0600_and_certs_public(ks: KeySet) -> None:
    assert _mode(ks.ca_key_path) == 0o600
    assert _mode(ks.out_dir) == 0o700
    for role in ks.roles.values():
        assert _mode(role.key_path) == 0o600, role.name
        assert _mode(role.cert_path) == 0o644, role.name


def test_certificates_chain_to_the_ca_with_the_right_names_and_usages(ks: KeySet) -> None:
    ca = _cert(ks.ca_cert_path)
    assert ca.extensions.get_extension_for_class(x509.BasicConstraints).value.ca is True
    store = verification.Store([ca])
    for role in ks.roles.values():
        cert = _cert(role.cert_path)
        cert.verify_directly_issued_by(ca)
        cn = cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)
        assert [a.value for a in cn] == [role.name]
        san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
        assert role.name in san.get_values_for_type(x509.DNSName)
        assert "localhost" in san.get_values_for_type(x509.DNSName)
        assert "127.0.0.1" in [str(ip) for ip in san.get_values_for_type(x509.IPAddress)]
        bc = cert.extensions.get_extension_for_class(x509.BasicConstraints)
        assert bc.critical and bc.value.ca is False
        ku = cert.extensions.get_extension_for_class(x509.KeyUsage).value
        assert ku.digital_signature and not ku.key_cert_sign
        eku = cert.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value
        assert set(eku) == {ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH}
        # The checks a TLS stack makes (RFC 5280 path + name), as server and as client.
        when = dt.datetime.now(dt.UTC)
        server = verification.PolicyBuilder().store(store).time(when).build_server_verifier(
            x509.DNSName(role.name))
        server.verify(cert, [])
        loopback = verification.PolicyBuilder().store(store).time(when).build_server_verifier(
            x509.IPAddress(ipaddress.ip_address("127.0.0.1")))
        loopback.verify(cert, [])
        client = verification.PolicyBuilder().store(store).time(when).build_client_verifier()
        client.verify(cert, [])
        assert isinstance(cert.public_key(), ec.EllipticCurvePublicKey)


def test_extra_sans_and_validity(ks: KeySet) -> None:
    cert = _cert(ks.role("uav1").cert_path)
    san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert "uav1.local" in san.get_values_for_type(x509.DNSName)
    assert "10.0.0.11" in [str(ip) for ip in san.get_values_for_type(x509.IPAddress)]
    life = cert.not_valid_after_utc - cert.not_valid_before_utc
    assert dt.timedelta(days=30) <= life <= dt.timedelta(days=30, minutes=10)


def test_a_certificate_from_another_ca_does_not_chain(ks: KeySet, tmp_path: Path) -> None:
    other = init_keys(tmp_path / "other", swarm=SWARM, agents=AGENTS)
    store = verification.Store([_cert(ks.ca_cert_path)])
    verifier = verification.PolicyBuilder().store(store).build_client_verifier()
    with pytest.raises(verification.VerificationError):
        verifier.verify(_cert(other.role("uav1").cert_path), [])


def test_configs_parse_in_zenoh_and_carry_tls_and_acl(ks: KeySet) -> None:
    acls = []
    for role in ks.roles.values():
        config = zenoh.Config.from_file(role.config_path)
        tls = json.loads(config.get_json("transport/link/tls"))
        assert tls["enable_mtls"] is True and tls["verify_name_on_connect"] is True
        assert Path(tls["root_ca_certificate"]) == ks.ca_cert_path
        assert Path(tls["listen_certificate"]) == role.cert_path
        assert Path(tls["connect_private_key"]) == role.key_path
        assert json.loads(config.get_json("transport/link/protocols")) == ["tls"]
        assert json.loads(config.get_json("scouting/multicast/enabled")) is False
        assert json.loads(config.get_json("mode")) == ("router" if role.kind == "router"
                                                       else "peer")
        for endpoint in json.loads(config.get_json("listen/endpoints")):
            assert endpoint.startswith("tls/")
        acl = json.loads(config.get_json("access_control"))
        assert acl["enabled"] is True and acl["default_permission"] == "deny"
        acls.append(acl)
    # Every node enforces the same swarm-wide ACL (the mesh needs it on every receiver).
    assert all(acl == acls[0] for acl in acls)


def _grants(acl: dict, name: str, message: str, flow: str = "ingress") -> set[str]:
    rules = {r["id"]: r for r in acl["rules"]}
    subject_ids = {s["id"] for s in acl["subjects"] if s.get("cert_common_names") == [name]}
    keys: set[str] = set()
    for policy in acl["policies"]:
        if subject_ids & set(policy["subjects"]):
            for rid in policy["rules"]:
                rule = rules[rid]
                if message in rule["messages"] and flow in rule["flows"]:
                    assert rule["permission"] == "allow"
                    keys |= set(rule["key_exprs"])
    return keys


def test_acl_grants_per_role() -> None:
    acl = acl_config(SWARM, {"uav1": "agent", "ground": "ground", "router": "router",
                             "sim": "sim"})
    assert _grants(acl, "uav1", "put") == {"swarm/alpha/uav1/**"}
    assert _grants(acl, "uav1", "liveliness_token") == {"swarm/alpha/uav1/**"}
    assert _grants(acl, "ground", "put") == {"swarm/alpha/ctl", "swarm/alpha/_$*/**"}
    assert _grants(acl, "router", "put") == {"swarm/alpha/**"}
    assert _grants(acl, "sim", "put") == {"swarm/alpha/*/uwb", "swarm/alpha/_ground/**"}
    for name in ("uav1", "ground", "router", "sim"):
        assert _grants(acl, name, "declare_subscriber") == {"swarm/alpha/**"}
        assert _grants(acl, name, "declare_liveliness_subscriber") == {"swarm/alpha/**"}
        assert _grants(acl, name, "put", "egress") == {"swarm/alpha/**"}
        assert _grants(acl, name, "query") == set()  # fovswarm uses no queryables
    assert _grants(acl, "stranger", "put") == set()
    for subject in acl["subjects"]:
        assert list(subject) == ["id", "cert_common_names"]  # CN only: no wildcard subject


def test_rerun_without_force_refuses_and_keeps_files(ks: KeySet) -> None:
    before = {p: p.read_bytes() for p in ks.out_dir.rglob("*") if p.is_file()}
    with pytest.raises(KeysExistError, match="--force"):
        init_keys(ks.out_dir, swarm=SWARM, agents=AGENTS)
    assert {p: p.read_bytes() for p in ks.out_dir.rglob("*") if p.is_file()} == before
    again = init_keys(ks.out_dir, swarm=SWARM, agents=("uav9",), force=True)
    assert again.ca_cert_path.read_bytes() != before[ks.ca_cert_path]  # a new CA
    assert sorted(p.name for p in (ks.out_dir / "roles").iterdir()) == [
        "ground", "router", "uav9"]


def test_cli_writes_refuses_and_names_bad_input(tmp_path: Path,
                                                capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "k"
    argv = ["--swarm", "s1", "--agents", "uav1,uav2", "--ground", "gs1,gs2", "--out", str(out)]
    assert keys_init_main(argv) == 0
    assert sorted(load_keyset(out).roles) == ["gs1", "gs2", "router", "uav1", "uav2"]
    capsys.readouterr()
    assert keys_init_main(argv) == 1
    assert "already holds a key set" in capsys.readouterr().err
    assert keys_init_main([*argv, "--force", "--json", "--key-type", "ed25519"]) == 0
    manifest = json.loads(capsys.readouterr().out)
    assert manifest["key_type"] == "ed25519"
    key = load_keyset(out).role("uav1").cert_path
    assert isinstance(_cert(key).public_key(), ed25519.Ed25519PublicKey)

    assert keys_init_main(["--swarm", "s1", "--agents", "uav 1", "--out", str(tmp_path / "b")]) == 1
    assert "agent name 'uav 1'" in capsys.readouterr().err
    assert not (tmp_path / "b").exists()


@pytest.mark.parametrize(
    ("kwargs", "error", "match"),
    [
        ({"agents": ["uav1", "uav1"]}, SecurityError, "given twice"),
        ({"agents": ["uav1"], "grounds": ["uav1"]}, SecurityError, "given twice"),
        ({"agents": []}, SecurityError, "at least one agent"),
        ({"agents": "uav1"}, SecurityError, "sequence"),
        ({"agents": ["_ground"]}, SecurityError, "reserved"),
        ({"agents": ["uav1"], "grounds": ["_recorder"]}, SecurityError, "reserved"),
        ({"agents": ["a/b"]}, InvalidIdError, "agent name"),
        ({"agents": ["uav1"], "days": 0}, SecurityError, "days"),
        ({"agents": ["uav1"], "hosts": {"uav7": ["x"]}}, SecurityError, "not a role"),
        ({"agents": ["uav1"], "hosts": {"uav1": ["bad host!"]}}, SecurityError, "SAN"),
        ({"agents": ["uav1"], "connect": ["tcp/1.2.3.4:7447"]}, SecurityError, "not a TLS"),
        ({"agents": ["uav1"], "key_type": "rsa"}, SecurityError, "key type"),
    ],
)
def test_bad_requests_name_what_is_wrong(tmp_path: Path, kwargs: dict, error: type,
                                         match: str) -> None:
    with pytest.raises(error, match=match):
        init_keys(tmp_path / "k", swarm=SWARM, **kwargs)
    assert not (tmp_path / "k").exists()


def test_connect_endpoints_are_baked_in(tmp_path: Path) -> None:
    ks = init_keys(tmp_path / "k", swarm=SWARM, agents=["uav1"],
                   connect=["tls/10.0.0.1:7447"])
    agent = zenoh.Config.from_file(ks.role("uav1").config_path)
    router = zenoh.Config.from_file(ks.role("router").config_path)
    assert json.loads(agent.get_json("connect/endpoints")) == ["tls/10.0.0.1:7447"]
    assert json.loads(router.get_json("listen/endpoints")) == ["tls/10.0.0.1:7447"]
    assert json.loads(router.get_json("connect/endpoints")) == []


def test_load_keyset_and_bus_options(ks: KeySet) -> None:
    loaded = load_keyset(ks.out_dir)
    assert loaded.roles == ks.roles and loaded.swarm == SWARM
    assert role_config_path(ks.out_dir, "uav2") == ks.role("uav2").config_path
    with pytest.raises(SecurityError, match="role 'uav7' is not in the key set"):
        role_config_path(ks.out_dir, "uav7")
    opts = secure_bus_options(ks.out_dir, "router", listen=("tls/127.0.0.1:7447",))
    assert opts.mode == "router" and opts.multicast is False
    assert Path(opts.config_file) == ks.role("router").config_path
    assert secure_bus_options(ks.out_dir, "uav1", connect=("tls/127.0.0.1:1",)).mode == "peer"
    with pytest.raises(SecurityError, match="not a TLS endpoint"):
        secure_bus_options(ks.out_dir, "uav1", connect=("tcp/127.0.0.1:7447",))


def test_load_keyset_errors_name_the_file(tmp_path: Path, ks: KeySet) -> None:
    with pytest.raises(SecurityError, match="no key set here"):
        load_keyset(tmp_path / "nothing")
    ks.role("uav2").key_path.unlink()
    with pytest.raises(SecurityError, match=r"uav2/key\.pem is missing"):
        load_keyset(ks.out_dir)
    (ks.out_dir / "manifest.json").write_text("{not json")
    with pytest.raises(SecurityError, match=r"manifest\.json: unreadable"):
        load_keyset(ks.out_dir)


def test_umask_does_not_loosen_or_tighten_modes(tmp_path: Path) -> None:
    old = os.umask(0o077)
    try:
        ks = init_keys(tmp_path / "k", swarm=SWARM, agents=["uav1"])
    finally:
        os.umask(old)
    assert _mode(ks.role("uav1").key_path) == 0o600
    assert _mode(ks.role("uav1").cert_path) == 0o644
