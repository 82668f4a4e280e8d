//! TLS with rustls (ring provider: no OpenSSL, no C toolchain beyond `cc`). The certificate chain and
//! key are PEM files from `[tls]`; they are re-read on SIGHUP and when either file changes, and a pair
//! that does not load keeps the one in force (a renewal script that writes the files one after the
//! other never takes the daemon down).

use std::path::{Path, PathBuf};
use std::sync::{Arc, RwLock};
use std::time::SystemTime;

use anyhow::{Context, Result};
use rustls_pki_types::pem::PemObject;
use rustls_pki_types::{CertificateDer, PrivateKeyDer};
use tokio_rustls::rustls::{self, ServerConfig};
use tokio_rustls::TlsAcceptor;

/// The acceptor in force and where it came from.
pub struct Tls {
    cert: PathBuf,
    key: PathBuf,
    acceptor: RwLock<TlsAcceptor>,
    mtimes: RwLock<(Option<SystemTime>, Option<SystemTime>)>,
}

fn mtime(p: &Path) -> Option<SystemTime> {
    std::fs::metadata(p).and_then(|m| m.modified()).ok()
}

/// A server config from PEM files.
pub fn server_config(cert: &Path, key: &Path) -> Result<ServerConfig> {
    let chain: Vec<CertificateDer<'static>> = CertificateDer::pem_file_iter(cert)
        .with_context(|| format!("reading certificates {}", cert.display()))?
        .collect::<Result<_, _>>()
        .with_context(|| format!("parsing certificates {}", cert.display()))?;
    anyhow::ensure!(!chain.is_empty(), "no certificate in {}", cert.display());
    let key = PrivateKeyDer::from_pem_file(key)
        .with_context(|| format!("reading private key {}", key.display()))?;
    // ring over aws-lc-rs: no cmake/nasm in the build. rustls marks it deprecated since 0.23.48 for
    // lacking post-quantum key exchange; classical ECDHE suites are what roadside clients speak today.
    #[allow(deprecated)]
    let provider = rustls::crypto::ring::default_provider();
    let mut cfg = ServerConfig::builder_with_provider(Arc::new(provider))
        .with_safe_default_protocol_versions()
        .context("TLS protocol versions")?
        .with_no_client_auth()
        .with_single_cert(chain, key)
        .context("certificate and key do not fit")?;
    cfg.alpn_protocols = vec![b"h2".to_vec(), b"http/1.1".to_vec()];
    Ok(cfg)
}

impl Tls {
    pub fn load(cert: &Path, key: &Path) -> Result<Tls> {
        let cfg = server_config(cert, key)?;
        Ok(Tls {
            cert: cert.to_path_buf(),
            key: key.to_path_buf(),
            acceptor: RwLock::new(TlsAcceptor::from(Arc::new(cfg))),
            mtimes: RwLock::new((mtime(cert), mtime(key))),
        })
    }

    pub fn acceptor(&self) -> TlsAcceptor {
        crate::sync::read(&self.acceptor).clone()
    }

    /// Re-reads the pair when `force` or when a file changed; Some(result) when it read.
    pub fn reload(&self, force: bool) -> Option<Result<()>> {
        let now = (mtime(&self.cert), mtime(&self.key));
        if !force && now == *crate::sync::read(&self.mtimes) {
            return None;
        }
        *crate::sync::write(&self.mtimes) = now;
        Some(server_config(&self.cert, &self.key).map(|cfg| {
            *crate::sync::write(&self.acceptor) = TlsAcceptor::from(Arc::new(cfg));
        }))
    }
}
