"""TLS for a console beyond loopback: `endoscan cert make` makes a self-signed pair, a real `endoscan serve` on it
answers https and wss that a client verifies against that certificate, and a bind beyond loopback without TLS is
refused unless --insecure-no-tls says so."""

from __future__ import annotations

import ipaddress
import json
import ssl
import stat

import httpx
import pytest
from cryptography import x509
from websockets.sync.client import connect

from endoscan.cli import main
from server.settings import bind_refusal
from server_harness import add_tokens, running_server


def _cert_make(capsys, out_dir) -> tuple[int, str, str]:
    code = main(["cert", "make", "--out", str(out_dir), "--name", "bench.example"])
    captured = capsys.readouterr()
    return code, captured.out, captured.err


@pytest.fixture(scope="module")
def certificate_pair(tmp_path_factory):
    out_dir = tmp_path_factory.mktemp("tls")
    assert main(["cert", "make", "--out", str(out_dir)]) == 0
    return out_dir / "endoscan-cert.pem", out_dir / "endoscan-key.pem"


def test_cert_make_writes_a_self_signed_pair_naming_the_machine(tmp_path, capsys):
    code, out, _ = _cert_make(capsys, tmp_path)
    assert code == 0 and "SHA-256 fingerprint" in out
    key = tmp_path / "endoscan-key.pem"
    assert stat.S_IMODE(key.stat().st_mode) == 0o600
    certificate = x509.load_pem_x509_certificate((tmp_path / "endoscan-cert.pem").read_bytes())
    assert certificate.issuer == certificate.subject
    names = certificate.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert ipaddress.ip_address("127.0.0.1") in names.get_values_for_type(x509.IPAddress)
    assert {"localhost", "bench.example"} <= set(names.get_values_for_type(x509.DNSName))
    code, _, error = _cert_make(capsys, tmp_path)
    assert code == 2 and "already exist" in error


def test_a_server_on_tls_answers_https_and_wss_verified_against_its_certificate(tmp_path, certificate_pair):
    certificate, key = certificate_pair
    with running_server(tmp_path, tokens={"alice": "surgeon"}, tls=(certificate, key)) as server:
        assert server.url.startswith("https://")
        with server.client("alice") as alice:
            assert alice.get("/api/session").json()["user"]["name"] == "alice"
        with pytest.raises(httpx.ConnectError, match="CERTIFICATE_VERIFY_FAILED"):
            httpx.get(f"{server.url}/api/session", headers=server.headers("alice"))  # the system's authorities
        with pytest.raises(httpx.HTTPError):
            httpx.get(f"http://127.0.0.1:{server.port}/api/session", headers=server.headers("alice"))
        context = ssl.create_default_context(cafile=str(certificate))
        with connect(server.ws_url("state", "alice"), ssl=context) as websocket:
            assert server.ws_url("state", "alice").startswith("wss://")
            assert json.loads(websocket.recv(timeout=10))["type"] == "hello"


def test_beyond_loopback_without_tls_is_refused_unless_explicitly_insecure(tmp_path, capsys, certificate_pair):
    add_tokens(tmp_path, {"alice": "surgeon"})
    code = main(["serve", "--data-dir", str(tmp_path), "--host", "0.0.0.0", "--port", "0", "--no-viewer"])
    error = capsys.readouterr().err
    assert code == 2 and "refusing to listen on 0.0.0.0 without TLS" in error
    assert "--tls-cert FILE --tls-key FILE" in error and "--insecure-no-tls" in error
    certificate, key = certificate_pair
    code = main(["serve", "--data-dir", str(tmp_path), "--host", "0.0.0.0", "--tls-cert", str(certificate)])
    assert code == 2 and "--tls-cert and --tls-key go together" in capsys.readouterr().err
    code = main(["serve", "--data-dir", str(tmp_path), "--tls-cert", str(certificate), "--tls-key", str(certificate)])
    assert code == 2 and "TLS:" in capsys.readouterr().err  # a certificate is not its key
    assert bind_refusal("0.0.0.0", True, tls=True, insecure_no_tls=False) is None
    assert bind_refusal("0.0.0.0", True, tls=False, insecure_no_tls=True) is None
    assert "without authentication" in (bind_refusal("0.0.0.0", False, tls=True, insecure_no_tls=True) or "")
    assert bind_refusal("127.0.0.1", False, tls=False, insecure_no_tls=False) is None
