"""`formation keys` and the secure configs, without a network: file modes, refusals, the policy's shape."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from launcher import keys, secure

ROOT = Path(__file__).resolve().parents[1]
SCENARIO_TOML = (ROOT / "tests" / "scenarios" / "secure-triangle.toml").read_text()


def formation(*args: str, umask: int | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "launcher.cli", *args], cwd=ROOT, capture_output=True, text=True,
                          timeout=60, preexec_fn=(lambda: os.umask(umask)) if umask is not None else None)


def test_cli_creates_0600_keys_even_with_umask_0_and_never_prints_them(tmp_path):
    d = tmp_path / "k"
    outs = [formation("keys", "init", str(d), umask=0)]
    outs += [formation("keys", "issue", str(d), *who, umask=0)
             for who in (["--vehicle", "2"], ["--operator"], ["--recorder"], ["--router"])]
    assert [r.returncode for r in outs] == [0] * 5, [r.stderr for r in outs]
    files = sorted(p.name for p in d.iterdir())
    assert files == ["ca.key", "ca.pem", "operator.key", "operator.pem", "recorder.key", "recorder.pem",
                     "router.key", "router.pem", "vehicle-2.key", "vehicle-2.pem"]
    for p in d.glob("*.key"):
        assert p.stat().st_mode & 0o777 == 0o600, p
    assert d.stat().st_mode & 0o777 == 0o700
    printed = "".join(r.stdout + r.stderr for r in outs)
    for p in d.glob("*.key"):
        body = [ln for ln in p.read_text().splitlines() if not ln.startswith("-----")]
        assert body and not any(ln in printed for ln in body)
    assert "PRIVATE" not in printed
    assert keys.cert_common_name(d / "vehicle-2.pem") == "vehicle-2"
    assert keys.cert_common_name(d / "operator.pem") == "operator"


def test_cli_refusals_are_one_line_exit_2(tmp_path):
    d = tmp_path / "k"
    assert formation("keys", "init", str(d)).returncode == 0
    ca_before = (d / "ca.pem").read_bytes()
    cases = [("keys", "init", str(d)),  # an existing CA is never replaced silently
             ("keys", "issue", str(tmp_path / "none"), "--operator"),  # no CA there
             ("keys", "issue", str(d), "--vehicle", "0"),
             ("keys", "issue", str(d), "--vehicle", "x"),
             ("keys", "issue", str(d)),
             ("keys", "issue", str(d), "--vehicle", "1", "--operator")]
    for args in cases:
        r = formation(*args)
        assert r.returncode == 2, (args, r.stderr)
        assert len(r.stderr.strip().splitlines()) == 1 and r.stdout == "", (args, r.stderr)
        assert "Traceback" not in r.stderr
    assert (d / "ca.pem").read_bytes() == ca_before
    assert formation("keys", "issue", str(d), "--vehicle", "3").returncode == 0
    again = formation("keys", "issue", str(d), "--vehicle", "3")
    assert again.returncode == 2 and "--force" in again.stderr
    key_before = (d / "vehicle-3.key").read_bytes()
    assert formation("keys", "issue", str(d), "--vehicle", "3", "--force").returncode == 0
    assert (d / "vehicle-3.key").read_bytes() != key_before
    assert (d / "vehicle-3.key").stat().st_mode & 0o777 == 0o600
    assert formation("keys", "init", str(d), "--force").returncode == 0
    assert (d / "ca.pem").read_bytes() != ca_before
    assert not list(d.glob(".*.tmp"))  # no temporary key file left behind


def test_member_certificates_are_signed_by_the_ca_with_loopback_sans(tmp_path):
    from cryptography import x509
    from cryptography.hazmat.primitives.asymmetric import ec

    keys.init_ca(tmp_path)
    m = keys.issue(tmp_path, "vehicle-7")
    cert = x509.load_pem_x509_certificate(m.cert.read_bytes())
    ca = x509.load_pem_x509_certificate((tmp_path / "ca.pem").read_bytes())
    cert.verify_directly_issued_by(ca)  # raises if not
    san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert san.get_values_for_type(x509.DNSName) == ["localhost"]
    assert [str(ip) for ip in san.get_values_for_type(x509.IPAddress)] == ["127.0.0.1"]
    assert not cert.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
    ca.public_key().verify(cert.signature, cert.tbs_certificate_bytes, ec.ECDSA(cert.signature_hash_algorithm))
    with pytest.raises(keys.KeysError):
        keys.issue(tmp_path, "admin")  # only the fleet's roles have names


def _rules_for(acl: dict, cn: str) -> list[dict]:
    sids = {s["id"] for s in acl["subjects"] if cn in s["cert_common_names"]}
    ids = {r for p in acl["policies"] if sids & set(p["subjects"]) for r in p["rules"]}
    return [r for r in acl["rules"] if r["id"] in ids]


def test_prepare_secure_run_writes_loopback_only_mtls_configs(tmp_path):
    from agent.scenario import load_scenario

    (tmp_path / "scenario.toml").write_text(SCENARIO_TOML)
    sc = load_scenario(str(tmp_path / "scenario.toml"))
    kd = tmp_path / "keys"
    keys.init_ca(kd)
    with pytest.raises(keys.KeysError, match="vehicle-1"):
        secure.prepare_secure_run(kd, sc, tmp_path / "run")  # refused before writing anything
    assert not (tmp_path / "run").exists()
    for cn in ("router", "operator", "recorder", "vehicle-1", "vehicle-2", "vehicle-3"):
        keys.issue(kd, cn)
    out = secure.prepare_secure_run(kd, sc, tmp_path / "run", port=17447)
    assert sorted(out["agent"]) == [1, 2, 3]
    paths = [out["router"], out["operator"], out["recorder"], *out["agent"].values()]
    for p in paths:
        assert Path(p).stat().st_mode & 0o777 == 0o600
        c = json.loads(Path(p).read_text())
        tls = c["transport"]["link"]["tls"]
        assert tls["enable_mtls"] is True and tls["root_ca_certificate"].endswith("ca.pem")
        assert c["scouting"]["multicast"]["enabled"] is False
        assert "BEGIN" not in Path(p).read_text()  # paths to keys, never keys
    router = json.loads(Path(out["router"]).read_text())
    assert router["mode"] == "router" and router["listen"]["endpoints"] == ["tls/127.0.0.1:17447"]
    for p in [out["operator"], out["recorder"], *out["agent"].values()]:
        c = json.loads(Path(p).read_text())
        assert c["mode"] == "client" and c["listen"]["endpoints"] == []
        assert c["connect"]["endpoints"] == ["tls/127.0.0.1:17447"] and "access_control" not in c
    acl = router["access_control"]
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    puts = {cn: sorted(k for r in _rules_for(acl, cn) if "put" in r["messages"] and r["flows"] == ["ingress"]
                       for k in r["key_exprs"])
            for cn in ("vehicle-1", "vehicle-2", "vehicle-3", "operator", "recorder")}
    assert puts == {"vehicle-1": ["formation/test/vehicle/1/**"], "vehicle-2": ["formation/test/vehicle/2/**"],
                    "vehicle-3": ["formation/test/vehicle/3/**"], "operator": ["formation/test/cmd"],
                    "recorder": []}
    ingress_recorder = {m for r in _rules_for(acl, "recorder") if r["flows"] == ["ingress"] for m in r["messages"]}
    assert ingress_recorder == {"declare_subscriber"}
    # vehicle 3 subscribes to its parents' state only (1 and 2) and to cmd
    subs3 = sorted(k for r in _rules_for(acl, "vehicle-3") if r["messages"] == ["declare_subscriber"]
                   and r["flows"] == ["ingress"] for k in r["key_exprs"])
    assert subs3 == ["formation/test/cmd", "formation/test/vehicle/1/state", "formation/test/vehicle/2/state"]
