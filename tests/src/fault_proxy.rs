//! A TCP proxy on 127.0.0.1 that injects network faults between clients and a server.
//!
//! Per connection, a seeded RNG (the proxy's seed mixed with the connection's number, so a
//! run replays) decides whether the connection is reset (`SO_LINGER` 0, so both ends see a
//! TCP RST) after a random time, whether the client's upload is cut (reset) after a random
//! number of bytes, and whether the bytes are forwarded in 1–16 byte fragments with small
//! delays. Faults can be switched off (new connections then pass untouched), e.g. for a final
//! drain. Optionally every forwarded byte is recorded per connection and direction, so a test
//! can read the protocol that actually went over the wire.

use std::net::SocketAddr;
use std::ops::Range;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use tokio::io::{AsyncRead, AsyncReadExt, AsyncWrite, AsyncWriteExt};
use tokio::net::{TcpListener, TcpStream};
use tokio::task::JoinSet;

/// What faults the proxy injects, and how often.
#[derive(Clone, Debug)]
pub struct FaultConfig {
    /// The seed of every per-connection decision.
    pub seed: u64,
    /// Probability that a connection is reset after a random time.
    pub reset_probability: f64,
    /// When a reset connection is reset, in milliseconds after it opened.
    pub reset_after_ms: Range<u64>,
    /// Probability that the client's upload is cut (reset) after a random byte.
    pub cut_probability: f64,
    /// After how many client bytes a cut connection is reset.
    pub cut_after_bytes: Range<u64>,
    /// Probability that a connection forwards in 1–16 byte fragments.
    pub fragment_probability: f64,
    /// Probability of a 1 ms pause after a fragment.
    pub pause_probability: f64,
    /// Whether to record every forwarded byte.
    pub record: bool,
}

impl FaultConfig {
    /// A mix of every fault, replayable from `seed`.
    pub fn new(seed: u64) -> Self {
        Self {
            seed,
            reset_probability: 0.4,
            reset_after_ms: 100..3000,
            cut_probability: 0.3,
            cut_after_bytes: 1..200_000,
            fragment_probability: 0.5,
            pause_probability: 0.05,
            record: false,
        }
    }
}

/// How many faults were injected.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct FaultCounts {
    /// Connections accepted.
    pub connections: u64,
    /// Connections reset after their random time.
    pub resets: u64,
    /// Uploads cut at their random byte.
    pub cuts: u64,
    /// Connections forwarded in small fragments.
    pub fragmented_connections: u64,
    /// Fragments written.
    pub fragments: u64,
    /// Bytes forwarded client → server.
    pub bytes_up: u64,
    /// Bytes forwarded server → client.
    pub bytes_down: u64,
}

#[derive(Default)]
struct Counters {
    connections: AtomicU64,
    resets: AtomicU64,
    cuts: AtomicU64,
    fragmented_connections: AtomicU64,
    fragments: AtomicU64,
    bytes_up: AtomicU64,
    bytes_down: AtomicU64,
}

/// The bytes one connection carried: client → server and server → client.
#[derive(Default)]
pub struct ConnectionRecord {
    /// Client → server.
    pub up: Mutex<Vec<u8>>,
    /// Server → client.
    pub down: Mutex<Vec<u8>>,
}

/// A running fault proxy; stopped (with every connection it holds) when dropped.
pub struct FaultProxy {
    /// Where clients connect.
    pub addr: SocketAddr,
    counters: Arc<Counters>,
    faults_on: Arc<AtomicBool>,
    records: Arc<Mutex<Vec<Arc<ConnectionRecord>>>>,
    task: tokio::task::JoinHandle<()>,
}

/// One connection's decisions.
struct Plan {
    reset_after: Option<Duration>,
    cut_after: Option<u64>,
    fragment: bool,
    pause: f64,
}

impl Plan {
    fn draw(config: &FaultConfig, rng: &mut ChaCha8Rng, faults_on: bool) -> Self {
        if !faults_on {
            return Self {
                reset_after: None,
                cut_after: None,
                fragment: false,
                pause: 0.0,
            };
        }
        let reset_after = rng
            .random_bool(config.reset_probability)
            .then(|| Duration::from_millis(rng.random_range(config.reset_after_ms.clone())));
        let cut_after = rng
            .random_bool(config.cut_probability)
            .then(|| rng.random_range(config.cut_after_bytes.clone()));
        let fragment = rng.random_bool(config.fragment_probability);
        Self {
            reset_after,
            cut_after,
            fragment,
            pause: config.pause_probability,
        }
    }
}

impl FaultProxy {
    /// Listens on a free loopback port and forwards every connection to `upstream`.
    pub async fn start(upstream: SocketAddr, config: FaultConfig) -> std::io::Result<Self> {
        let listener = TcpListener::bind("127.0.0.1:0").await?;
        let addr = listener.local_addr()?;
        let counters = Arc::new(Counters::default());
        let faults_on = Arc::new(AtomicBool::new(true));
        let records: Arc<Mutex<Vec<Arc<ConnectionRecord>>>> = Arc::default();
        let task = tokio::spawn(accept_loop(
            listener,
            upstream,
            config,
            counters.clone(),
            faults_on.clone(),
            records.clone(),
        ));
        Ok(Self {
            addr,
            counters,
            faults_on,
            records,
            task,
        })
    }

    /// `http://<addr>`.
    pub fn base(&self) -> String {
        format!("http://{}", self.addr)
    }

    /// Switches faults on or off for connections opened from now on.
    pub fn set_faults(&self, on: bool) {
        self.faults_on.store(on, Ordering::SeqCst);
    }

    /// The faults injected so far.
    pub fn counts(&self) -> FaultCounts {
        let c = &self.counters;
        let get = |a: &AtomicU64| a.load(Ordering::SeqCst);
        FaultCounts {
            connections: get(&c.connections),
            resets: get(&c.resets),
            cuts: get(&c.cuts),
            fragmented_connections: get(&c.fragmented_connections),
            fragments: get(&c.fragments),
            bytes_up: get(&c.bytes_up),
            bytes_down: get(&c.bytes_down),
        }
    }

    /// The recorded bytes of every connection so far (empty unless `record` was set), as
    /// `(client → server, server → client)`, in the order the connections were accepted.
    pub fn records(&self) -> Vec<(Vec<u8>, Vec<u8>)> {
        let records = self.records.lock().unwrap_or_else(|p| p.into_inner());
        records
            .iter()
            .map(|r| {
                let up = r.up.lock().unwrap_or_else(|p| p.into_inner()).clone();
                let down = r.down.lock().unwrap_or_else(|p| p.into_inner()).clone();
                (up, down)
            })
            .collect()
    }
}

impl Drop for FaultProxy {
    fn drop(&mut self) {
        self.task.abort();
    }
}

async fn accept_loop(
    listener: TcpListener,
    upstream: SocketAddr,
    config: FaultConfig,
    counters: Arc<Counters>,
    faults_on: Arc<AtomicBool>,
    records: Arc<Mutex<Vec<Arc<ConnectionRecord>>>>,
) {
    // Dropping the set (when this task is aborted) aborts every connection task.
    let mut connections = JoinSet::new();
    let mut index = 0u64;
    loop {
        let accepted = tokio::select! {
            a = listener.accept() => a,
            Some(_) = connections.join_next(), if !connections.is_empty() => continue,
        };
        let Ok((client, _)) = accepted else { continue };
        index += 1;
        counters.connections.fetch_add(1, Ordering::SeqCst);
        let mut rng =
            ChaCha8Rng::seed_from_u64(config.seed ^ index.wrapping_mul(0x9E37_79B9_7F4A_7C15));
        let plan = Plan::draw(&config, &mut rng, faults_on.load(Ordering::SeqCst));
        let record = config.record.then(|| {
            let r = Arc::new(ConnectionRecord::default());
            records
                .lock()
                .unwrap_or_else(|p| p.into_inner())
                .push(r.clone());
            r
        });
        connections.spawn(serve(client, upstream, plan, rng, counters.clone(), record));
    }
}

/// How a pump ended.
#[derive(Debug, PartialEq, Eq)]
enum PumpEnd {
    /// The source closed (or failed); the destination's write side was shut down.
    Closed,
    /// The cut byte count was reached.
    Cut,
}

enum Direction {
    Up,
    Down,
}

struct Pump<'a> {
    rng: ChaCha8Rng,
    fragment: bool,
    pause_probability: f64,
    cut_after: Option<u64>,
    counters: &'a Counters,
    record: Option<&'a Mutex<Vec<u8>>>,
    direction: Direction,
}

impl Pump<'_> {
    async fn run(
        mut self,
        mut from: impl AsyncRead + Unpin,
        mut to: impl AsyncWrite + Unpin,
    ) -> PumpEnd {
        let mut buf = vec![0u8; 16 * 1024];
        let mut forwarded = 0u64;
        loop {
            let n = match from.read(&mut buf).await {
                Ok(0) | Err(_) => {
                    let _ = to.shutdown().await;
                    return PumpEnd::Closed;
                }
                Ok(n) => n,
            };
            let mut chunk = &buf[..n];
            let mut cut = false;
            if let Some(limit) = self.cut_after {
                let room = limit.saturating_sub(forwarded) as usize;
                if chunk.len() >= room {
                    chunk = &chunk[..room];
                    cut = true;
                }
            }
            if self.forward(chunk, &mut to).await.is_err() {
                return PumpEnd::Closed;
            }
            forwarded += chunk.len() as u64;
            if cut {
                return PumpEnd::Cut;
            }
        }
    }

    async fn forward(
        &mut self,
        mut chunk: &[u8],
        to: &mut (impl AsyncWrite + Unpin),
    ) -> std::io::Result<()> {
        while !chunk.is_empty() {
            let size = if self.fragment {
                self.rng.random_range(1..=16usize).min(chunk.len())
            } else {
                chunk.len()
            };
            to.write_all(&chunk[..size]).await?;
            to.flush().await?;
            if let Some(r) = self.record {
                r.lock()
                    .unwrap_or_else(|p| p.into_inner())
                    .extend_from_slice(&chunk[..size]);
            }
            let bytes = match self.direction {
                Direction::Up => &self.counters.bytes_up,
                Direction::Down => &self.counters.bytes_down,
            };
            bytes.fetch_add(size as u64, Ordering::Relaxed);
            if self.fragment {
                self.counters.fragments.fetch_add(1, Ordering::Relaxed);
                if self.rng.random_bool(self.pause_probability) {
                    tokio::time::sleep(Duration::from_millis(1)).await;
                }
            }
            chunk = &chunk[size..];
        }
        Ok(())
    }
}

async fn serve(
    mut client: TcpStream,
    upstream: SocketAddr,
    plan: Plan,
    mut rng: ChaCha8Rng,
    counters: Arc<Counters>,
    record: Option<Arc<ConnectionRecord>>,
) {
    let Ok(mut server) = TcpStream::connect(upstream).await else {
        let _ = client.set_zero_linger();
        return;
    };
    let _ = client.set_nodelay(true);
    let _ = server.set_nodelay(true);
    if plan.fragment {
        counters
            .fragmented_connections
            .fetch_add(1, Ordering::SeqCst);
    }
    let up_rng = ChaCha8Rng::seed_from_u64(rng.random());
    let down_rng = ChaCha8Rng::seed_from_u64(rng.random());
    let reset = {
        let (cr, cw) = client.split();
        let (sr, sw) = server.split();
        let up = Pump {
            rng: up_rng,
            fragment: plan.fragment,
            pause_probability: plan.pause,
            cut_after: plan.cut_after,
            counters: &counters,
            record: record.as_deref().map(|r| &r.up),
            direction: Direction::Up,
        }
        .run(cr, sw);
        let down = Pump {
            rng: down_rng,
            fragment: plan.fragment,
            pause_probability: plan.pause,
            cut_after: None,
            counters: &counters,
            record: record.as_deref().map(|r| &r.down),
            direction: Direction::Down,
        }
        .run(sr, cw);
        let fault = async {
            match plan.reset_after {
                Some(d) => tokio::time::sleep(d).await,
                None => std::future::pending().await,
            }
        };
        tokio::pin!(up, down, fault);
        let (mut up_done, mut down_done) = (false, false);
        loop {
            tokio::select! {
                end = &mut up, if !up_done => {
                    up_done = true;
                    if end == PumpEnd::Cut {
                        counters.cuts.fetch_add(1, Ordering::SeqCst);
                        break true;
                    }
                }
                _ = &mut down, if !down_done => down_done = true,
                _ = &mut fault => {
                    counters.resets.fetch_add(1, Ordering::SeqCst);
                    break true;
                }
            }
            if up_done && down_done {
                break false;
            }
        }
    };
    if reset {
        // Closing with a zero linger sends RST to both ends.
        let _ = client.set_zero_linger();
        let _ = server.set_zero_linger();
    }
}
