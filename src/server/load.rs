//! A load generator for the API benchmark (`dacoop bench-api` runs it in a second
//! process): live-stream clients counting frames and bytes, and REST clients timing
//! keep-alive requests. A minimal HTTP/1.1 client over TCP: enough for our own server.

use std::net::SocketAddr;
use std::time::{Duration, Instant};

use serde_json::json;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::TcpStream;

/// Runs `live` stream clients and `rest` clients (each looping on GET `path`) against
/// `addr` for `seconds`, and reports what they saw.
pub async fn run(
    addr: SocketAddr,
    live: usize,
    rest: usize,
    path: &str,
    seconds: f64,
) -> std::io::Result<serde_json::Value> {
    let until = Instant::now() + Duration::from_secs_f64(seconds);
    let mut streams = Vec::new();
    for _ in 0..live {
        streams.push(tokio::spawn(stream_client(addr, until)));
    }
    let mut getters = Vec::new();
    for _ in 0..rest {
        getters.push(tokio::spawn(rest_client(addr, path.to_string(), until)));
    }
    let (mut frames, mut bytes) = (Vec::new(), Vec::new());
    for s in streams {
        let (f, b) = s.await.map_err(std::io::Error::other)??;
        frames.push(f);
        bytes.push(b);
    }
    let (mut lat, mut errors) = (Vec::new(), 0u64);
    for g in getters {
        let (l, e) = g.await.map_err(std::io::Error::other)??;
        lat.extend(l);
        errors += e;
    }
    lat.sort_by(|a, b| a.total_cmp(b));
    let q = |p: f64| (!lat.is_empty()).then(|| lat[((lat.len() - 1) as f64 * p).round() as usize]);
    let per_client_bps: Vec<f64> = bytes.iter().map(|&b| b as f64 / seconds).collect();
    Ok(json!({
        "seconds": seconds,
        "live_clients": live,
        "live_frames_per_s_per_client": frames.iter().map(|&f| f as f64 / seconds).collect::<Vec<_>>(),
        "live_bytes_per_s_per_client": per_client_bps,
        "rest_clients": rest,
        "rest_path": path,
        "rest_requests": lat.len(),
        "rest_errors": errors,
        "rest_requests_per_s": lat.len() as f64 / seconds,
        "rest_p50_ms": q(0.5),
        "rest_p99_ms": q(0.99),
        "rest_max_ms": lat.last(),
    }))
}

/// One live-stream client: frames and bytes received until `until`.
async fn stream_client(addr: SocketAddr, until: Instant) -> std::io::Result<(u64, u64)> {
    let mut s = TcpStream::connect(addr).await?;
    let req =
        format!("GET /api/v1/live HTTP/1.1\r\nHost: {addr}\r\nAccept: text/event-stream\r\n\r\n");
    s.write_all(req.as_bytes()).await?;
    let (mut frames, mut bytes) = (0u64, 0u64);
    let mut buf = vec![0u8; 64 * 1024];
    let mut carry: Vec<u8> = Vec::new();
    let needle = b"event: frame";
    while Instant::now() < until {
        let left = until.saturating_duration_since(Instant::now());
        let n = match tokio::time::timeout(left, s.read(&mut buf)).await {
            Ok(r) => r?,
            Err(_) => break,
        };
        if n == 0 {
            break;
        }
        bytes += n as u64;
        carry.extend_from_slice(&buf[..n]);
        let mut i = 0;
        while let Some(p) = find(&carry[i..], needle) {
            frames += 1;
            i += p + needle.len();
        }
        let keep = carry.len().saturating_sub(needle.len());
        carry.drain(..keep.max(i).min(carry.len()));
    }
    Ok((frames, bytes))
}

fn find(h: &[u8], n: &[u8]) -> Option<usize> {
    h.windows(n.len()).position(|w| w == n)
}

/// One REST client: request latencies (ms) and failed requests until `until`.
async fn rest_client(
    addr: SocketAddr,
    path: String,
    until: Instant,
) -> std::io::Result<(Vec<f64>, u64)> {
    let mut s = TcpStream::connect(addr).await?;
    s.set_nodelay(true)?;
    let req = format!("GET {path} HTTP/1.1\r\nHost: {addr}\r\n\r\n");
    let (mut lat, mut errors) = (Vec::new(), 0u64);
    let mut buf = Vec::with_capacity(64 * 1024);
    let mut chunk = vec![0u8; 64 * 1024];
    while Instant::now() < until {
        let t = Instant::now();
        s.write_all(req.as_bytes()).await?;
        buf.clear();
        // Headers, then Content-Length bytes of body.
        let (head_end, len) = loop {
            let n = s.read(&mut chunk).await?;
            if n == 0 {
                return Ok((lat, errors + 1));
            }
            buf.extend_from_slice(&chunk[..n]);
            if let Some(p) = find(&buf, b"\r\n\r\n") {
                let head = String::from_utf8_lossy(&buf[..p]).to_ascii_lowercase();
                let len = head
                    .lines()
                    .find_map(|l| l.strip_prefix("content-length:"))
                    .and_then(|v| v.trim().parse::<usize>().ok())
                    .unwrap_or(0);
                if !head.starts_with("http/1.1 200") {
                    errors += 1;
                }
                break (p + 4, len);
            }
        };
        while buf.len() < head_end + len {
            let n = s.read(&mut chunk).await?;
            if n == 0 {
                return Ok((lat, errors + 1));
            }
            buf.extend_from_slice(&chunk[..n]);
        }
        lat.push(t.elapsed().as_secs_f64() * 1000.0);
    }
    Ok((lat, errors))
}

/// Runs `n` Foxglove viewers on the live view at `url` (`ws://…/`) for `seconds`: each
/// subscribes to every channel advertised and counts messages and bytes.
pub async fn foxglove(url: &str, n: usize, seconds: f64) -> std::io::Result<serde_json::Value> {
    let until = Instant::now() + Duration::from_secs_f64(seconds);
    let mut viewers = Vec::new();
    for _ in 0..n {
        viewers.push(tokio::spawn(foxglove_viewer(url.to_string(), until)));
    }
    let (mut messages, mut bytes) = (Vec::new(), Vec::new());
    for v in viewers {
        let (m, b) = v.await.map_err(std::io::Error::other)??;
        messages.push(m as f64 / seconds);
        bytes.push(b as f64 / seconds);
    }
    Ok(json!({
        "foxglove_clients": n,
        "foxglove_messages_per_s_per_client": messages,
        "foxglove_bytes_per_s_per_client": bytes,
    }))
}

/// One Foxglove viewer: (messages, bytes) of message data received until `until`.
async fn foxglove_viewer(url: String, until: Instant) -> std::io::Result<(u64, u64)> {
    use futures_util::{SinkExt, StreamExt};
    use tokio_tungstenite::tungstenite::client::IntoClientRequest;
    use tokio_tungstenite::tungstenite::Message;
    let bad = |e: tokio_tungstenite::tungstenite::Error| std::io::Error::other(e.to_string());
    let mut req = url.as_str().into_client_request().map_err(bad)?;
    req.headers_mut().insert(
        "sec-websocket-protocol",
        tokio_tungstenite::tungstenite::http::HeaderValue::from_static("foxglove.sdk.v1"),
    );
    let host = url
        .trim_start_matches("ws://")
        .split('/')
        .next()
        .unwrap_or_default();
    let tcp = TcpStream::connect(host).await?;
    let (mut ws, _) = tokio_tungstenite::client_async(req, tcp)
        .await
        .map_err(bad)?;
    let (mut messages, mut bytes, mut next_id) = (0u64, 0u64, 1u64);
    while Instant::now() < until {
        let left = until.saturating_duration_since(Instant::now());
        let msg = match tokio::time::timeout(left, ws.next()).await {
            Ok(Some(m)) => m.map_err(bad)?,
            Ok(None) | Err(_) => break,
        };
        match msg {
            Message::Text(t) => {
                let v: serde_json::Value = serde_json::from_str(&t).unwrap_or_default();
                if v["op"] == "advertise" {
                    let subs: Vec<serde_json::Value> = v["channels"]
                        .as_array()
                        .into_iter()
                        .flatten()
                        .map(|c| {
                            next_id += 1;
                            json!({"id": next_id, "channelId": c["id"]})
                        })
                        .collect();
                    let sub = json!({"op": "subscribe", "subscriptions": subs});
                    ws.send(Message::text(sub.to_string())).await.map_err(bad)?;
                }
            }
            Message::Binary(b) => {
                messages += 1;
                bytes += b.len() as u64;
            }
            _ => {}
        }
    }
    Ok((messages, bytes))
}

/// One request on a fresh connection: (status, body). For the benchmark's setup.
pub async fn request(
    addr: SocketAddr,
    method: &str,
    path: &str,
    body: &str,
) -> std::io::Result<(u16, String)> {
    let mut s = TcpStream::connect(addr).await?;
    // The server refuses state-changing requests without it, even with an empty body.
    let ct = if method == "GET" {
        ""
    } else {
        "Content-Type: application/json\r\n"
    };
    let req = format!(
        "{method} {path} HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\n{ct}Content-Length: {}\r\n\r\n{body}",
        body.len()
    );
    s.write_all(req.as_bytes()).await?;
    let mut out = Vec::new();
    s.read_to_end(&mut out).await?;
    let text = String::from_utf8_lossy(&out).into_owned();
    let code = text
        .split_whitespace()
        .nth(1)
        .and_then(|c| c.parse().ok())
        .unwrap_or(0);
    let body = text
        .split_once("\r\n\r\n")
        .map(|(_, b)| b.to_string())
        .unwrap_or_default();
    Ok((code, body))
}
