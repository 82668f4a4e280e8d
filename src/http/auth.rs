//! Who may do what: bearer tokens with roles, and the browser `Origin` check.
//!
//! A token names a *source* (its `name`) and holds roles:
//!
//! | role | routes |
//! |---|---|
//! | `ingest` | `POST /v1/tracks`, `GET /v1/ingest`; the vehicles it writes are `name/id` |
//! | `clock` | with `ingest`: its vehicles count for the scene clock (give it to the road's tracker) |
//! | `read` | predictions, the stream, vehicles, status, quality, `/v1/map`, `/readyz` |
//! | `metrics` | `/metrics` |
//!
//! `/healthz` and the map page's static files (`/`, `/page.js`, `/page.css`) need none. Tokens
//! come from `auth.tokens_file` (TOML, re-read when it changes and on SIGHUP; a file that does not
//! parse keeps the tokens in force) and `auth.tokens` (inline, `name:role+role:secret;...`, e.g.
//! from `DEEPTRACK_AUTH_TOKENS`). Without any token the daemon
//! binds loopback only (`server::start` says so) and every local client has every role.
//!
//! Secrets are kept as SHA-256 digests and compared in constant time. A WebSocket client that cannot
//! set headers (a browser) may pass `?access_token=` on the upgrade request. A request that carries an
//! `Origin` (every browser request does) must come from the daemon's own origin or one listed in
//! `auth.allowed_origins`: a web page an operator happens to open cannot inject vehicles.
//!
//! The `Host` a request names must be an IP literal, `localhost` or one of `auth.allowed_hosts`
//! ([`Auth::check_host`]): a DNS-rebinding page reaches the daemon under the page's own name, so its
//! requests (and its same-origin `Origin`) are refused, with or without tokens.
//!
//! Every reload that changes the tokens bumps [`Auth::changes`]; open WebSockets re-check their
//! token then ([`Auth::still_holds`]) and close when it was removed or lost the role.

use std::path::{Path, PathBuf};
use std::sync::{Arc, RwLock};
use std::time::SystemTime;

use anyhow::{bail, Context, Result};
use axum::http::{header, HeaderMap};
use serde::Deserialize;
use sha2::{Digest, Sha256};
use tokio::sync::watch;

use crate::config::AuthConfig;

/// Roles as bits.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Roles(u8);

impl Roles {
    pub const INGEST: Roles = Roles(1);
    pub const CLOCK: Roles = Roles(2);
    pub const READ: Roles = Roles(4);
    pub const METRICS: Roles = Roles(8);
    pub const ALL: Roles = Roles(15);

    pub fn has(self, r: Roles) -> bool {
        self.0 & r.0 == r.0
    }

    /// The role names, in the order of the role table.
    pub fn names(self) -> Vec<&'static str> {
        let all = [
            (Roles::INGEST, "ingest"),
            (Roles::CLOCK, "clock"),
            (Roles::READ, "read"),
            (Roles::METRICS, "metrics"),
        ];
        all.iter()
            .filter(|(r, _)| self.has(*r))
            .map(|(_, n)| *n)
            .collect()
    }

    fn parse(name: &str) -> Result<Roles> {
        Ok(match name {
            "ingest" => Roles::INGEST,
            "clock" => Roles::CLOCK,
            "read" => Roles::READ,
            "metrics" => Roles::METRICS,
            _ => bail!("unknown role {name:?} (ingest, clock, read, metrics)"),
        })
    }
}

/// The caller of a request, once authenticated.
#[derive(Debug, Clone)]
pub struct Principal {
    /// Source name (vehicle-id namespace); `""` for the anonymous local client.
    pub name: Arc<str>,
    pub roles: Roles,
    /// The digest of the token it presented (none for the anonymous client): what a reload checks.
    pub key: Option<[u8; 32]>,
}

impl Principal {
    /// The scene source its updates come from: its name, driving the clock with the `clock` role.
    pub fn source(&self) -> crate::scene::Source<'_> {
        crate::scene::Source {
            name: &self.name,
            drives_clock: self.roles.has(Roles::CLOCK),
        }
    }

    pub fn anonymous() -> Principal {
        Principal {
            name: "".into(),
            roles: Roles::ALL,
            key: None,
        }
    }

    pub fn is_anonymous(&self) -> bool {
        self.key.is_none()
    }
}

#[derive(Debug, Clone)]
struct Entry {
    digest: [u8; 32],
    principal: Principal,
}

/// The tokens in force.
#[derive(Debug, Clone, Default)]
pub struct TokenSet {
    entries: Vec<Entry>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct FileToken {
    name: String,
    token: String,
    roles: Vec<String>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct TokenFile {
    #[serde(default)]
    token: Vec<FileToken>,
}

fn digest(secret: &str) -> [u8; 32] {
    Sha256::digest(secret.as_bytes()).into()
}

fn ct_eq(a: &[u8; 32], b: &[u8; 32]) -> bool {
    a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

impl TokenSet {
    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }

    pub fn len(&self) -> usize {
        self.entries.len()
    }

    /// Who the tokens are (names and roles, never secrets): what `deeptrack check-config` shows.
    pub fn principals(&self) -> impl Iterator<Item = &Principal> {
        self.entries.iter().map(|e| &e.principal)
    }

    fn add(&mut self, name: &str, roles: &[&str], secret: &str) -> Result<()> {
        if !crate::scene::Source::valid_name(name) {
            bail!("token name {name:?}: 1..=32 of [A-Za-z0-9_.-]");
        }
        if secret.len() < 16 || secret.chars().any(|c| c.is_whitespace() || c.is_control()) {
            bail!("token {name:?}: the secret needs 16 or more printable characters");
        }
        let mut r = Roles(0);
        for role in roles {
            r = Roles(r.0 | Roles::parse(role.trim())?.0);
        }
        if r.0 == 0 {
            bail!("token {name:?} has no role");
        }
        let d = digest(secret);
        if self.entries.iter().any(|e| ct_eq(&e.digest, &d)) {
            bail!("token {name:?}: the same secret is given twice");
        }
        self.entries.push(Entry {
            digest: d,
            principal: Principal {
                name: name.into(),
                roles: r,
                key: Some(d),
            },
        });
        Ok(())
    }

    /// `name:role+role:secret;...`
    pub fn parse_inline(&mut self, text: &str) -> Result<()> {
        for part in text.split(';').map(str::trim).filter(|p| !p.is_empty()) {
            let mut it = part.splitn(3, ':');
            let (Some(name), Some(roles), Some(secret)) = (it.next(), it.next(), it.next()) else {
                bail!(
                    "auth.tokens: expected name:role+role:secret, got {} fields",
                    part.split(':').count()
                );
            };
            let roles: Vec<&str> = roles.split('+').collect();
            self.add(name, &roles, secret)?;
        }
        Ok(())
    }

    pub fn parse_file_text(&mut self, text: &str) -> Result<()> {
        let f: TokenFile = toml::from_str(text).context("tokens file")?;
        for t in f.token {
            let roles: Vec<&str> = t.roles.iter().map(String::as_str).collect();
            self.add(&t.name, &roles, &t.token)?;
        }
        Ok(())
    }

    /// The principal of a presented secret.
    pub fn lookup(&self, secret: &str) -> Option<Principal> {
        self.lookup_digest(&digest(secret))
    }

    fn lookup_digest(&self, d: &[u8; 32]) -> Option<Principal> {
        // every entry is compared, so the time does not tell which one matched
        let mut found = None;
        for e in &self.entries {
            if ct_eq(&e.digest, d) {
                found = Some(e.principal.clone());
            }
        }
        found
    }
}

/// The tokens of a config: inline ones and the file's.
pub fn load(cfg: &AuthConfig) -> Result<TokenSet> {
    let mut set = TokenSet::default();
    set.parse_inline(&cfg.tokens).context("auth.tokens")?;
    if !cfg.tokens_file.is_empty() {
        let text = std::fs::read_to_string(&cfg.tokens_file)
            .with_context(|| format!("reading auth.tokens_file {}", cfg.tokens_file))?;
        set.parse_file_text(&text)
            .with_context(|| format!("auth.tokens_file {}", cfg.tokens_file))?;
    }
    Ok(set)
}

/// The tokens in force, swapped whole on reload.
pub struct Auth {
    cfg: AuthConfig,
    /// Tokens were configured at start: the daemon runs authenticated for good (an emptied file then
    /// refuses everyone instead of opening up).
    pub required: bool,
    tokens: RwLock<Arc<TokenSet>>,
    file_mtime: RwLock<Option<SystemTime>>,
    /// Bumped on every reload that took effect.
    generation: watch::Sender<u64>,
}

fn mtime(p: &Path) -> Option<SystemTime> {
    std::fs::metadata(p).and_then(|m| m.modified()).ok()
}

/// Why a request was refused.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Denied {
    /// No token, or one that is not known: 401.
    Unauthenticated,
    /// A known token without the role: 403.
    Forbidden,
    /// A browser origin that is not allowed: 403.
    Origin,
    /// A `Host` the daemon is not known by (DNS rebinding): 421.
    Host,
}

impl Denied {
    pub fn code(self) -> &'static str {
        match self {
            Denied::Unauthenticated => "unauthenticated",
            Denied::Forbidden => "forbidden",
            Denied::Origin => "origin_not_allowed",
            Denied::Host => "host_not_allowed",
        }
    }
}

impl Auth {
    pub fn new(cfg: &AuthConfig) -> Result<Auth> {
        let set = load(cfg)?;
        let path = PathBuf::from(&cfg.tokens_file);
        Ok(Auth {
            cfg: cfg.clone(),
            required: !set.is_empty() || !cfg.tokens_file.is_empty(),
            tokens: RwLock::new(Arc::new(set)),
            file_mtime: RwLock::new(if cfg.tokens_file.is_empty() {
                None
            } else {
                mtime(&path)
            }),
            generation: watch::Sender::new(0),
        })
    }

    pub fn tokens(&self) -> Arc<TokenSet> {
        crate::sync::read(&self.tokens).clone()
    }

    /// Re-reads the tokens (when `force`, or when the file changed). Returns Some(result) when it
    /// read; a failed read keeps the tokens in force.
    pub fn reload(&self, force: bool) -> Option<Result<usize>> {
        if self.cfg.tokens_file.is_empty() {
            return None;
        }
        let m = mtime(Path::new(&self.cfg.tokens_file));
        if !force && m == *crate::sync::read(&self.file_mtime) {
            return None;
        }
        *crate::sync::write(&self.file_mtime) = m;
        Some(load(&self.cfg).map(|set| {
            let n = set.len();
            *crate::sync::write(&self.tokens) = Arc::new(set);
            self.generation.send_modify(|g| *g += 1);
            n
        }))
    }

    /// Resolves (changes) after each reload that took effect: open sockets re-check their token.
    pub fn changes(&self) -> watch::Receiver<u64> {
        self.generation.subscribe()
    }

    /// Whether `p` still holds `role` under the tokens in force (its token was not removed, renamed
    /// or stripped of the role). The anonymous client of a daemon without tokens always does.
    pub fn still_holds(&self, p: &Principal, role: Roles) -> bool {
        match &p.key {
            None => !self.required,
            Some(k) => self
                .tokens()
                .lookup_digest(k)
                .is_some_and(|q| q.name == p.name && q.roles.has(role)),
        }
    }

    /// The `Host` rule: an IP literal (no DNS name, so no rebinding), `localhost`, or a name in
    /// `auth.allowed_hosts`; the port is not checked. No Host at all (HTTP/1.0) is not a browser.
    pub fn check_host(&self, host: Option<&str>) -> Result<(), Denied> {
        let Some(host) = host else { return Ok(()) };
        let name = host_name(host.trim()).ok_or(Denied::Host)?;
        if name.parse::<std::net::IpAddr>().is_ok()
            || name.eq_ignore_ascii_case("localhost")
            || self
                .cfg
                .allowed_hosts
                .iter()
                .any(|h| h.trim_end_matches('.').eq_ignore_ascii_case(name))
        {
            Ok(())
        } else {
            Err(Denied::Host)
        }
    }

    /// Checks a request for `role`. `query_token` is the `access_token` of a WebSocket upgrade.
    pub fn check(
        &self,
        headers: &HeaderMap,
        query_token: Option<&str>,
        role: Roles,
    ) -> Result<Principal, Denied> {
        self.check_origin(headers)?;
        if !self.required {
            return Ok(Principal::anonymous());
        }
        let bearer = headers
            .get(header::AUTHORIZATION)
            .and_then(|v| v.to_str().ok())
            .and_then(|v| {
                let (scheme, rest) = v.trim().split_once(' ')?;
                scheme.eq_ignore_ascii_case("bearer").then(|| rest.trim())
            });
        let secret = bearer.or(query_token).ok_or(Denied::Unauthenticated)?;
        let p = self
            .tokens()
            .lookup(secret)
            .ok_or(Denied::Unauthenticated)?;
        if p.roles.has(role) {
            Ok(p)
        } else {
            Err(Denied::Forbidden)
        }
    }

    /// An `Origin` is allowed when listed, or when it is the request's own `Host` (which passed
    /// [`Auth::check_host`], so a rebinding name never counts as the daemon's own origin).
    fn check_origin(&self, headers: &HeaderMap) -> Result<(), Denied> {
        let Some(origin) = headers.get(header::ORIGIN) else {
            return Ok(()); // not a browser
        };
        let origin = origin.to_str().map_err(|_| Denied::Origin)?.trim();
        if self
            .cfg
            .allowed_origins
            .iter()
            .any(|o| o == "*" || o.eq_ignore_ascii_case(origin))
        {
            return Ok(());
        }
        // same origin: scheme://host[:port] whose authority is the Host we were reached at
        let host = headers.get(header::HOST).and_then(|v| v.to_str().ok());
        let authority = origin.split_once("://").map(|(_, a)| a);
        match (host, authority) {
            (Some(h), Some(a)) if h.eq_ignore_ascii_case(a) => Ok(()),
            _ => Err(Denied::Origin),
        }
    }
}

/// The name of `host[:port]` or `[v6]:port`, without the port and a trailing dot.
fn host_name(host: &str) -> Option<&str> {
    if let Some(rest) = host.strip_prefix('[') {
        let (v6, tail) = rest.split_once(']')?;
        return (tail.is_empty() || tail.strip_prefix(':').is_some_and(is_port)).then_some(v6);
    }
    let name = match host.rsplit_once(':') {
        Some((n, p)) if is_port(p) => n,
        Some(_) => return None,
        None => host,
    };
    let name = name.strip_suffix('.').unwrap_or(name);
    (!name.is_empty()).then_some(name)
}

fn is_port(p: &str) -> bool {
    !p.is_empty() && p.len() <= 5 && p.bytes().all(|b| b.is_ascii_digit())
}

#[cfg(test)]
mod tests {
    use super::*;
    use axum::http::HeaderValue;

    fn auth(inline: &str, origins: &[&str]) -> Auth {
        Auth::new(&AuthConfig {
            tokens: inline.into(),
            allowed_origins: origins.iter().map(|s| s.to_string()).collect(),
            reload_interval_s: 1.0,
            ..Default::default()
        })
        .unwrap()
    }

    fn headers(pairs: &[(&str, &str)]) -> HeaderMap {
        let mut h = HeaderMap::new();
        for (k, v) in pairs {
            h.insert(
                axum::http::HeaderName::from_bytes(k.as_bytes()).unwrap(),
                HeaderValue::from_str(v).unwrap(),
            );
        }
        h
    }

    #[test]
    fn a_poisoned_token_table_still_checks_every_request() {
        // `read().unwrap()` here answered every later request with a panic (a 500 at best)
        let a = auth("tmc:read:fedcba9876543210", &[]);
        crate::sync::poison_rw(&a.tokens);
        let h = headers(&[("authorization", "Bearer fedcba9876543210")]);
        assert!(a.check(&h, None, Roles::READ).is_ok());
        assert_eq!(
            a.check(&HeaderMap::new(), None, Roles::READ).unwrap_err(),
            Denied::Unauthenticated
        );
    }

    #[test]
    fn roles_and_secrets() {
        let a = auth(
            "radar:ingest+clock:0123456789abcdef; tmc:read:fedcba9876543210",
            &[],
        );
        assert!(a.required);
        let radar = a
            .check(
                &headers(&[("authorization", "Bearer 0123456789abcdef")]),
                None,
                Roles::INGEST,
            )
            .unwrap();
        assert_eq!(
            (&*radar.name, radar.roles.has(Roles::CLOCK)),
            ("radar", true)
        );
        let h = headers(&[("authorization", "bearer fedcba9876543210")]);
        assert!(a.check(&h, None, Roles::READ).is_ok());
        assert_eq!(
            a.check(&h, None, Roles::INGEST).unwrap_err(),
            Denied::Forbidden
        );
        assert_eq!(
            a.check(&HeaderMap::new(), None, Roles::READ).unwrap_err(),
            Denied::Unauthenticated
        );
        let wrong = headers(&[("authorization", "Bearer 0123456789abcdeX")]);
        assert_eq!(
            a.check(&wrong, None, Roles::INGEST).unwrap_err(),
            Denied::Unauthenticated
        );
        assert!(a
            .check(&HeaderMap::new(), Some("fedcba9876543210"), Roles::READ)
            .is_ok());
    }

    #[test]
    fn bad_token_specs_are_refused() {
        for bad in [
            "radar:ingest:short",
            "radar:fly:0123456789abcdef",
            "ra/dar:ingest:0123456789abcdef",
            "radar:ingest",
            "a:read:0123456789abcdef;b:read:0123456789abcdef",
        ] {
            let mut s = TokenSet::default();
            assert!(s.parse_inline(bad).is_err(), "{bad}");
        }
    }

    #[test]
    fn origins() {
        let a = auth("", &["https://tmc.example"]);
        assert!(!a.required);
        let ok = |pairs: &[(&str, &str)]| a.check(&headers(pairs), None, Roles::INGEST).is_ok();
        assert!(ok(&[]), "no Origin: not a browser");
        assert!(ok(&[("origin", "https://tmc.example")]));
        assert!(ok(&[
            ("origin", "http://127.0.0.1:8080"),
            ("host", "127.0.0.1:8080")
        ]));
        assert!(!ok(&[
            ("origin", "https://evil.example"),
            ("host", "127.0.0.1:8080")
        ]));
        assert!(!ok(&[("origin", "null")]));
    }

    #[test]
    fn the_file_reloads_and_a_broken_file_keeps_the_tokens() {
        // removed when dropped, whether the test passes or panics
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path();
        let p = dir.join("tokens.toml");
        let write = |text: &str| std::fs::write(&p, text).unwrap();
        write("[[token]]\nname = \"a\"\ntoken = \"aaaaaaaaaaaaaaaa\"\nroles = [\"read\"]\n");
        let a = Auth::new(&AuthConfig {
            tokens_file: p.to_string_lossy().into(),
            reload_interval_s: 1.0,
            ..Default::default()
        })
        .unwrap();
        assert!(a.tokens().lookup("aaaaaaaaaaaaaaaa").is_some());
        write("[[token]]\nname = \"b\"\ntoken = \"bbbbbbbbbbbbbbbb\"\nroles = [\"read\"]\n");
        assert_eq!(a.reload(true).unwrap().unwrap(), 1);
        assert!(a.tokens().lookup("aaaaaaaaaaaaaaaa").is_none());
        assert!(a.tokens().lookup("bbbbbbbbbbbbbbbb").is_some());
        write("not toml [[[");
        assert!(a.reload(true).unwrap().is_err());
        assert!(a.tokens().lookup("bbbbbbbbbbbbbbbb").is_some(), "kept");
    }

    #[test]
    fn hosts_are_ip_literals_localhost_or_configured() {
        let mut a = auth("", &[]);
        for ok in [
            "127.0.0.1:8080",
            "127.0.0.1",
            "[::1]:8080",
            "[::1]",
            "localhost:8080",
            "LOCALHOST",
            "localhost.:80",
            "10.1.2.3:443",
        ] {
            assert_eq!(a.check_host(Some(ok)), Ok(()), "{ok}");
        }
        for bad in [
            "evil.example:8080",
            "evil.example",
            "localhost.evil.example:8080",
            "127.0.0.1.nip.io:8080",
            "[::1]x",
            "host:port",
            ":8080",
            "",
        ] {
            assert_eq!(a.check_host(Some(bad)), Err(Denied::Host), "{bad}");
        }
        assert_eq!(a.check_host(None), Ok(()), "HTTP/1.0 has no Host");
        a.cfg.allowed_hosts = vec!["rsu-12.example".into()];
        assert_eq!(a.check_host(Some("RSU-12.example:8443")), Ok(()));
        assert_eq!(a.check_host(Some("rsu-13.example:8443")), Err(Denied::Host));
    }

    #[test]
    fn a_reload_tells_sockets_whether_their_token_still_holds() {
        // removed when dropped, whether the test passes or panics
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path();
        let file = dir.join("tokens.toml");
        let write = |roles: &str| {
            std::fs::write(
                &file,
                format!(
                    "[[token]]\nname = \"tmc\"\ntoken = \"0123456789abcdef\"\nroles = [{roles}]\n"
                ),
            )
            .unwrap()
        };
        write("\"read\", \"metrics\"");
        let a = Auth::new(&AuthConfig {
            tokens_file: file.display().to_string(),
            reload_interval_s: 1.0,
            ..Default::default()
        })
        .unwrap();
        let h = headers(&[("authorization", "Bearer 0123456789abcdef")]);
        let p = a.check(&h, None, Roles::READ).unwrap();
        let changes = a.changes();
        assert!(a.still_holds(&p, Roles::READ));
        write("\"metrics\"");
        assert!(a.reload(true).unwrap().is_ok());
        assert!(changes.has_changed().unwrap(), "the reload is announced");
        assert!(!a.still_holds(&p, Roles::READ), "the role was taken away");
        assert!(a.still_holds(&p, Roles::METRICS));
        std::fs::write(&file, "").unwrap();
        assert!(a.reload(true).unwrap().is_ok());
        assert!(!a.still_holds(&p, Roles::METRICS), "the token was removed");
        assert!(
            !a.still_holds(&Principal::anonymous(), Roles::READ),
            "tokens are required"
        );
        assert!(auth("", &[]).still_holds(&Principal::anonymous(), Roles::INGEST));
    }
}
