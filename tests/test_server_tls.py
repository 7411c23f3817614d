"""formation-server over TLS (rustls): a self-signed certificate made in the test; a TLS client
works, a plaintext client fails clearly; TLS alone allows a non-loopback bind."""

from __future__ import annotations

import datetime
import ipaddress
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("dm_env_rpc")
x509 = pytest.importorskip("cryptography.x509")
from cryptography.hazmat.primitives import hashes, serialization  # noqa: E402
from cryptography.hazmat.primitives.asymmetric import ec  # noqa: E402
from cryptography.x509.oid import NameOID  # noqa: E402
from dm_env_rpc.v1 import dm_env_rpc_pb2 as pb  # noqa: E402
from dm_env_rpc.v1 import tensor_utils as tu  # noqa: E402

import formation_gym  # noqa: E402
from formation_gym import remote  # noqa: E402
from test_server_support import server_binary, start  # noqa: E402


@pytest.fixture(scope="module")
def cert(tmp_path_factory):
    """(cert.pem, key.pem) of a self-signed certificate for localhost and 127.0.0.1."""
    key = ec.generate_private_key(ec.SECP256R1())
    name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "localhost")])
    now = datetime.datetime.now(datetime.timezone.utc)
    c = (
        x509.CertificateBuilder()
        .subject_name(name)
        .issuer_name(name)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(minutes=5))
        .not_valid_after(now + datetime.timedelta(days=1))
        .add_extension(
            x509.SubjectAlternativeName([x509.DNSName("localhost"), x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]),
            critical=False,
        )
        .add_extension(x509.BasicConstraints(ca=True, path_length=None), critical=True)
        .sign(key, hashes.SHA256())
    )
    d = tmp_path_factory.mktemp("tls")
    (d / "cert.pem").write_bytes(c.public_bytes(serialization.Encoding.PEM))
    (d / "key.pem").write_bytes(
        key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption())
    )
    return str(d / "cert.pem"), str(d / "key.pem")


def test_a_tls_client_works_and_a_plaintext_client_fails(cert):
    cert_pem, key_pem = cert
    with start("--tls-cert", cert_pem, "--tls-key", key_pem) as server:
        env = remote.BatchEnv(server.address, "paper_fig1_v0", 4, tls_ca=cert_pem)
        try:
            local = formation_gym.BatchEnv("paper_fig1_v0", 4)
            np.testing.assert_array_equal(env.reset(seed=3)[0], local.reset(seed=3)[0])
            a = np.full((4, 3, 2), 0.5, np.float32)
            np.testing.assert_array_equal(env.step(a)[0], local.step(a)[0])
        finally:
            env.close()
        c = remote.connect(server.address, tls_ca=Path(cert_pem).read_bytes())
        try:
            assert c.send(pb.CreateWorldRequest(settings={"scenario": tu.pack_tensor("paper_fig1_v0")})).world_name
        finally:
            c.close()
        # A plaintext client never gets a channel: a clear error within its timeout, no hang.
        with pytest.raises(ConnectionError, match=f"cannot reach formation-server at {server.address} within 2"):
            remote.connect(server.address, timeout=2)
        assert server.alive()


def test_tls_alone_allows_a_non_loopback_bind_and_a_bad_key_is_refused(cert, tmp_path):
    cert_pem, key_pem = cert
    env = {k: v for k, v in os.environ.items() if k != "FORMATION_GYM_TOKEN"}
    log = tmp_path / "stderr"
    with (
        open(log, "w") as err,
        start("--host", "0.0.0.0", "--tls-cert", cert_pem, "--tls-key", key_pem, env=env, stderr=err) as server,
    ):
        c = remote.connect(f"127.0.0.1:{server.port}", tls_ca=cert_pem)
        c.close()
    assert "WARNING" not in log.read_text()
    bad = tmp_path / "bad.pem"
    bad.write_text("not a key\n")
    p = subprocess.run(
        [server_binary(), "--port", "0", "--tls-cert", cert_pem, "--tls-key", str(bad)],
        capture_output=True,
        text=True,
        timeout=10,
    )
    assert p.returncode == 1
    assert "TLS certificate or key" in p.stderr
    p = subprocess.run([server_binary(), "--tls-cert", cert_pem], capture_output=True, text=True, timeout=10)
    assert p.returncode == 2 and "--tls-cert: needs --tls-key" in p.stderr


def test_serve_from_python_with_tls(cert):
    cert_pem, key_pem = cert
    server = formation_gym.serve(port=0, tls_cert=cert_pem, tls_key=key_pem)
    try:
        env = remote.parallel_env(f"127.0.0.1:{server.port}", "paper_fig1_v0", tls_ca=cert_pem)
        obs, _ = env.reset(seed=0)
        assert set(obs) == set(env.possible_agents)
        env.close()
    finally:
        server.stop(1.0)
    with pytest.raises(formation_gym.OptionsError, match="tls_cert: needs tls_key"):
        formation_gym.serve(port=0, tls_cert=cert_pem)


def test_the_cli_serves_tls_and_names_a_missing_key(cert):
    cert_pem, key_pem = cert
    p = subprocess.run(
        [sys.executable, "-m", "formation_gym.cli", "serve", "--port", "0", "--tls-cert", cert_pem],
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert p.returncode != 0 and "tls_cert: needs tls_key" in p.stderr, p.stderr
    serve = [sys.executable, "-m", "formation_gym.cli", "serve", "--port", "0"]
    proc = subprocess.Popen(
        [*serve, "--tls-cert", cert_pem, "--tls-key", key_pem],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert proc.stdout is not None
        address = proc.stdout.readline().split(" on ")[1].split()[0]
        c = remote.connect(address, tls_ca=cert_pem)
        c.close()
    finally:
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=10) == 0
        if proc.stdout is not None:
            proc.stdout.close()
