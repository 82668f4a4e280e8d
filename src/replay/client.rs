//! The daemon as `deeptrack replay` sees it: its typed replies over HTTP, and its WebSocket routes.

use std::time::{Duration, Instant};

use anyhow::{ensure, Context, Result};
use tokio_tungstenite::tungstenite::client::IntoClientRequest;

use crate::api;

/// A WebSocket to the daemon.
pub type Socket =
    tokio_tungstenite::WebSocketStream<tokio_tungstenite::MaybeTlsStream<tokio::net::TcpStream>>;

pub struct Client {
    http: reqwest::Client,
    url: String,
    token: Option<String>,
}

impl Client {
    pub fn new(url: &str, token: Option<String>) -> Result<Client> {
        Ok(Client {
            http: reqwest::Client::builder()
                .timeout(Duration::from_secs(10))
                .build()?,
            url: url.trim_end_matches('/').to_string(),
            token,
        })
    }

    fn get(&self, path: &str) -> reqwest::RequestBuilder {
        let req = self.http.get(format!("{}{path}", self.url));
        match &self.token {
            Some(t) => req.bearer_auth(t),
            None => req,
        }
    }

    pub async fn status(&self) -> Result<api::Status> {
        self.get("/v1/status")
            .send()
            .await
            .with_context(|| format!("daemon not reachable at {}", self.url))?
            .error_for_status()
            .context("daemon status")?
            .json::<api::Status>()
            .await
            .context("daemon status is not a status reply")
    }

    /// The status once the scene is empty (at most 30 s): the vehicles of an earlier run would
    /// outvote a replay's first frames on the scene clock (the daemon's quiet fallback evicts them
    /// within seconds).
    pub async fn status_on_empty_scene(&self) -> Result<api::Status> {
        let mut status = self.status().await?;
        let until = Instant::now() + Duration::from_secs(30);
        while status.tracked > 0 && Instant::now() < until {
            tokio::time::sleep(Duration::from_millis(100)).await;
            status = self.status().await?;
        }
        if status.tracked > 0 {
            tracing::warn!(
                tracked = status.tracked,
                "the daemon still tracks vehicles; replaying beside them"
            );
        }
        Ok(status)
    }

    /// `POST /v1/mixture/reset`: the mixture starts over (the token needs the `clock` role).
    pub async fn reset_mixture(&self) -> Result<api::MixtureReset> {
        let req = self.http.post(format!("{}/v1/mixture/reset", self.url));
        let req = match &self.token {
            Some(t) => req.bearer_auth(t),
            None => req,
        };
        let r = req.send().await.context("POST /v1/mixture/reset")?;
        ensure!(
            r.status().is_success(),
            "POST /v1/mixture/reset: {}",
            r.status()
        );
        Ok(r.json().await?)
    }

    /// `GET /v1/quality`, None when it cannot be read.
    pub async fn quality(&self) -> Option<api::QualityReport> {
        match self.get("/v1/quality").send().await {
            Ok(r) if r.status().is_success() => r.json().await.ok(),
            _ => None,
        }
    }

    pub async fn socket(&self, path: &str) -> Result<Socket> {
        let mut req = ws_url(&self.url, path).into_client_request()?;
        if let Some(t) = &self.token {
            req.headers_mut()
                .insert("authorization", format!("Bearer {t}").parse()?);
        }
        let (s, _) = tokio_tungstenite::connect_async(req)
            .await
            .with_context(|| format!("connecting to {path}"))?;
        Ok(s)
    }
}

fn ws_url(http: &str, path: &str) -> String {
    let base = http.trim_end_matches('/');
    let base = if let Some(r) = base.strip_prefix("http://") {
        format!("ws://{r}")
    } else if let Some(r) = base.strip_prefix("https://") {
        format!("wss://{r}")
    } else {
        base.to_string()
    };
    format!("{base}{path}")
}

#[cfg(test)]
mod tests {
    #[test]
    fn websocket_urls_follow_the_scheme() {
        assert_eq!(super::ws_url("http://a:1/", "/x"), "ws://a:1/x");
        assert_eq!(super::ws_url("https://a", "/x"), "wss://a/x");
    }
}
