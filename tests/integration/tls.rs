//! HTTPS on loopback, with a CA and a certificate for 127.0.0.1 that the test makes: pages and
//! the API over TLS, a `Secure` session cookie, HSTS, plain HTTP and untrusted clients refused,
//! and certificate files that are wrong named in the error.

use std::path::{Path, PathBuf};

use scoopnet_tests::{OPERATOR, TestServer};
use scoopnet_web as web;
use serde_json::json;

/// A CA, a server certificate it signed for `localhost` and 127.0.0.1, and the server's key,
/// as PEM files in `dir`: (ca, cert, key).
fn certificates(dir: &Path, name: &str) -> (PathBuf, PathBuf, PathBuf) {
    let ca_key = rcgen::KeyPair::generate().unwrap();
    let mut ca_params = rcgen::CertificateParams::new(Vec::<String>::new()).unwrap();
    ca_params.is_ca = rcgen::IsCa::Ca(rcgen::BasicConstraints::Unconstrained);
    ca_params.distinguished_name.push(
        rcgen::DnType::CommonName,
        format!("scoopnet test CA {name}"),
    );
    let ca = rcgen::CertifiedIssuer::self_signed(ca_params, ca_key).unwrap();
    let key = rcgen::KeyPair::generate().unwrap();
    let params =
        rcgen::CertificateParams::new(vec!["localhost".to_owned(), "127.0.0.1".to_owned()])
            .unwrap();
    let cert = params.signed_by(&key, &ca).unwrap();
    std::fs::create_dir_all(dir).unwrap();
    let paths = (
        dir.join(format!("{name}-ca.pem")),
        dir.join(format!("{name}-cert.pem")),
        dir.join(format!("{name}-key.pem")),
    );
    std::fs::write(&paths.0, ca.pem()).unwrap();
    std::fs::write(&paths.1, cert.pem()).unwrap();
    std::fs::write(&paths.2, key.serialize_pem()).unwrap();
    paths
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn https_serves_with_a_secure_cookie_and_hsts_and_refuses_plain_http_and_strangers() {
    let dir = std::env::temp_dir().join(format!("scoopnet-tls-{}", std::process::id()));
    let (ca, cert, key) = certificates(&dir, "server");
    let (other_ca, _, _) = certificates(&dir, "other");
    let server = TestServer::start("tls", |config| {
        config.cells = 1;
        config.tls_cert = Some(cert.clone());
        config.tls_key = Some(key.clone());
    })
    .await;
    let addr = server.addr;
    let ca_pem = std::fs::read(&ca).unwrap();
    let origin = format!("https://{addr}");

    let health = web::client::https(addr, "127.0.0.1", &ca_pem, "GET", "/healthz", &[], None)
        .await
        .unwrap();
    assert_eq!(health.status, 200, "{}", health.text());
    assert_eq!(
        health.header("strict-transport-security"),
        Some(web::tls::HSTS)
    );

    let body = json!({"username": OPERATOR.0, "password": OPERATOR.1}).to_string();
    let login = web::client::https(
        addr,
        "localhost",
        &ca_pem,
        "POST",
        "/api/login",
        &[("origin", &origin)],
        Some(body.as_bytes()),
    )
    .await
    .unwrap();
    assert_eq!(login.status, 200, "{}", login.text());
    let set_cookie = login.header("set-cookie").unwrap();
    assert!(set_cookie.contains("; Secure"), "{set_cookie}");
    let cookie = set_cookie.split(';').next().unwrap().to_owned();
    let cells = web::client::https(
        addr,
        "127.0.0.1",
        &ca_pem,
        "GET",
        "/api/cells",
        &[("cookie", &cookie)],
        None,
    )
    .await
    .unwrap();
    assert_eq!(cells.status, 200, "{}", cells.text());

    // Over HTTPS, the server's own host on plain HTTP is a foreign origin.
    let plain_origin = format!("http://{addr}");
    let refused = web::client::https(
        addr,
        "127.0.0.1",
        &ca_pem,
        "POST",
        "/api/logout",
        &[("cookie", &cookie), ("origin", &plain_origin)],
        Some(b"{}"),
    )
    .await
    .unwrap();
    assert_eq!(refused.status, 403, "{}", refused.text());

    // Plain HTTP gets no answer; a client that trusts another CA does not connect.
    let plain = web::client::http(addr, "GET", "/healthz", &[], None).await;
    assert!(
        plain.as_ref().map_or(true, |r| r.status != 200),
        "plain HTTP answered: {plain:?}"
    );
    let other_pem = std::fs::read(&other_ca).unwrap();
    let stranger =
        web::client::https(addr, "127.0.0.1", &other_pem, "GET", "/healthz", &[], None).await;
    assert!(
        stranger.is_err(),
        "a certificate it does not trust: {stranger:?}"
    );

    // Files that are wrong are named.
    let missing = web::tls::server_config(&dir.join("absent.pem"), &key).unwrap_err();
    assert!(format!("{missing:#}").contains("absent.pem"), "{missing:#}");
    let (_, other_cert, _) = certificates(&dir, "mismatch");
    let mismatched = web::tls::server_config(&other_cert, &key).unwrap_err();
    assert!(
        format!("{mismatched:#}").contains("do not go together"),
        "{mismatched:#}"
    );
    let not_pem = dir.join("not.pem");
    std::fs::write(&not_pem, "hello").unwrap();
    let empty = web::tls::server_config(&not_pem, &key).unwrap_err();
    assert!(format!("{empty:#}").contains("not.pem"), "{empty:#}");
    server.stop().await;
    let _ = std::fs::remove_dir_all(&dir);
}
