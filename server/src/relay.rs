//! The live relay between server instances through NATS (`--nats`), see
//! docs/server.md "Several instances: live relay through NATS".
//!
//! Core NATS publish/subscribe only (no JetStream: a live message nobody receives is not
//! kept). Subjects:
//! - `telearm.live.<patient uuid>`: the patient's live messages (the JSON text the browsers
//!   get), published by the instance whose agent uploads them;
//! - `telearm.watch`: interest. Every [`WATCH_INTERVAL`] (and at once when a patient gets
//!   its first local viewer, or the connection comes back) an instance with local viewers
//!   publishes `{"instance":"<uuid>","patients":["<uuid>",...]}`; instances cache it for
//!   [`WATCH_TTL`]. An ingesting instance serialises and publishes a patient's messages only
//!   while another instance announced interest in that patient within the TTL.
//!
//! The connection is made with `no_echo`: an instance never receives what it published, so
//! a viewer on the agent's own instance gets every message once, from the in-process
//! channel (no NATS round trip), and the messages from elsewhere through its subscription.
//!
//! Publishing never waits: messages go through a bounded queue of [`OUTBOX`] messages to one
//! publishing task (which keeps their order); when the queue is full, or while the
//! connection is down, messages are dropped and counted. The client reconnects by itself
//! (also when NATS is not up at start); the state is a [`RelayState`] that live viewers and
//! `/healthz` report.

use std::collections::HashMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use futures_util::StreamExt;
use tokio::sync::{broadcast, mpsc, watch};
use uuid::Uuid;

/// How often an instance with local viewers announces them on `telearm.watch`.
pub const WATCH_INTERVAL: Duration = Duration::from_secs(1);
/// How long an announcement of interest stays valid (three missed announcements).
pub const WATCH_TTL: Duration = Duration::from_secs(3);
/// Messages queued for publishing before new ones are dropped.
pub const OUTBOX: usize = 1024;
/// The subject of interest announcements.
pub const WATCH_SUBJECT: &str = "telearm.watch";
/// Longest wait between two attempts to reconnect.
const MAX_RECONNECT_DELAY: Duration = Duration::from_secs(1);

/// The subject of a patient's live messages.
pub fn live_subject(patient: Uuid) -> String {
    format!("telearm.live.{patient}")
}

/// The relay's connection to NATS.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RelayState {
    /// Not connected yet since the start.
    Connecting,
    /// Connected.
    Connected,
    /// The connection was lost; the client is reconnecting.
    Reconnecting,
}

impl RelayState {
    /// As in `/healthz`.
    pub fn as_str(self) -> &'static str {
        match self {
            RelayState::Connecting => "connecting",
            RelayState::Connected => "connected",
            RelayState::Reconnecting => "reconnecting",
        }
    }
}

#[derive(serde::Serialize, serde::Deserialize)]
struct Announcement {
    instance: Uuid,
    patients: Vec<Uuid>,
}

/// One instance's NATS side of the live hub (see the module doc).
pub struct Relay {
    client: async_nats::Client,
    instance: Uuid,
    outbox: mpsc::Sender<(Uuid, String)>,
    /// Patients watched on other instances, until when.
    interest: Mutex<HashMap<Uuid, Instant>>,
    /// Patients with a local viewer whose subscription is in place (announced), with the
    /// number of such subscriptions (an old one may still be ending as a new one starts).
    announced: Mutex<HashMap<Uuid, usize>>,
    state: watch::Receiver<RelayState>,
    published: AtomicU64,
    dropped: AtomicU64,
}

impl std::fmt::Debug for Relay {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Relay")
            .field("instance", &self.instance)
            .field("state", &*self.state.borrow())
            .finish_non_exhaustive()
    }
}

impl Relay {
    /// Connects to `url` in the background (retrying until NATS is up) and starts the
    /// publishing, interest and announcement tasks, which end at `shutdown`. Fails only on
    /// a URL that cannot be used.
    pub async fn start(url: &str, shutdown: watch::Receiver<bool>) -> anyhow::Result<Arc<Relay>> {
        let instance = Uuid::new_v4();
        let (state_tx, state) = watch::channel(RelayState::Connecting);
        let url_for_log = url.to_owned();
        let client = async_nats::ConnectOptions::new()
            .name(format!("telearm-server {instance}"))
            .no_echo()
            .retry_on_initial_connect()
            .max_reconnects(None)
            .connection_timeout(Duration::from_secs(2))
            .reconnect_delay_callback(|attempts| {
                // 0, 100, 200, ... ms, then every second: NATS is on the same host or LAN.
                let ms = 100u64.saturating_mul(attempts.saturating_sub(1) as u64);
                Duration::from_millis(ms).min(MAX_RECONNECT_DELAY)
            })
            .event_callback(move |event| {
                let state_tx = state_tx.clone();
                let url = url_for_log.clone();
                async move {
                    match event {
                        async_nats::Event::Connected => {
                            tracing::info!(%url, "NATS connected: live relay between instances on");
                            state_tx.send_replace(RelayState::Connected);
                        }
                        async_nats::Event::Disconnected => {
                            tracing::warn!(%url, "NATS connection lost: live relay reconnecting (ingestion is not affected)");
                            state_tx.send_replace(RelayState::Reconnecting);
                        }
                        async_nats::Event::Closed => {
                            tracing::warn!(%url, "NATS connection closed");
                            state_tx.send_replace(RelayState::Reconnecting);
                        }
                        other => tracing::warn!(%url, "NATS: {other}"),
                    }
                }
            })
            .connect(url)
            .await
            .map_err(|e| anyhow::anyhow!("NATS {url}: {e}"))?;
        tracing::info!(%url, %instance, "live relay through NATS (connecting in the background)");
        let (outbox, outbox_rx) = mpsc::channel(OUTBOX);
        let relay = Arc::new(Relay {
            client,
            instance,
            outbox,
            interest: Mutex::new(HashMap::new()),
            announced: Mutex::new(HashMap::new()),
            state,
            published: AtomicU64::new(0),
            dropped: AtomicU64::new(0),
        });
        tokio::spawn(publish_task(relay.clone(), outbox_rx, shutdown.clone()));
        tokio::spawn(interest_task(relay.clone(), shutdown.clone()));
        tokio::spawn(announce_task(relay.clone(), shutdown));
        Ok(relay)
    }

    /// This instance's id (in its announcements and its NATS connection name).
    pub fn instance(&self) -> Uuid {
        self.instance
    }

    /// The connection's state, to watch.
    pub fn state(&self) -> watch::Receiver<RelayState> {
        self.state.clone()
    }

    /// Whether another instance watches `patient` (announced within [`WATCH_TTL`]).
    pub fn wanted(&self, patient: Uuid) -> bool {
        let mut map = lock(&self.interest);
        match map.get(&patient) {
            Some(until) if *until > Instant::now() => true,
            Some(_) => {
                map.remove(&patient);
                false
            }
            None => false,
        }
    }

    /// Queues a message for the patient's subject; never waits (drops it when the queue is
    /// full).
    pub fn offer(&self, patient: Uuid, text: String) {
        if self.outbox.try_send((patient, text)).is_err() {
            self.count_dropped();
        }
    }

    fn count_dropped(&self) {
        let n = self.dropped.fetch_add(1, Ordering::Relaxed) + 1;
        if n.is_power_of_two() {
            tracing::warn!(
                dropped = n,
                "live relay: messages dropped (NATS down or too slow); viewers on other instances miss them"
            );
        }
    }

    /// For `/healthz`: state, patients watched here and elsewhere, messages published and
    /// dropped since the start.
    pub fn health(&self) -> serde_json::Value {
        let now = Instant::now();
        let elsewhere = lock(&self.interest).values().filter(|t| **t > now).count();
        serde_json::json!({
            "state": self.state.borrow().as_str(),
            "instance": self.instance,
            "watched_here": lock(&self.announced).len(),
            "watched_elsewhere": elsewhere,
            "published": self.published.load(Ordering::Relaxed),
            "dropped": self.dropped.load(Ordering::Relaxed),
        })
    }

    /// Subscribes to the patient's subject for this instance's viewers: every message from
    /// another instance goes to `local`. Announces the interest at once; the returned
    /// guard's `ready` becomes true when the subscription and the announcement have reached
    /// NATS. Dropping the guard unsubscribes and stops announcing.
    pub fn watch(
        self: &Arc<Self>,
        patient: Uuid,
        local: broadcast::Sender<Arc<str>>,
    ) -> Subscription {
        let (ready_tx, ready) = watch::channel(false);
        let relay = self.clone();
        let task = tokio::spawn(async move {
            let mut sub = match relay.client.subscribe(live_subject(patient)).await {
                Ok(s) => s,
                Err(e) => {
                    tracing::warn!(%patient, "live relay: cannot subscribe: {e}");
                    return;
                }
            };
            let _announced = Announced::new(relay.clone(), patient);
            // The SUB went out before this on the same connection, so no instance can see
            // the announcement before NATS routes the patient's messages here.
            relay.announce(vec![patient]).await;
            let _ = tokio::time::timeout(Duration::from_secs(1), relay.client.flush()).await;
            ready_tx.send_replace(true);
            while let Some(msg) = sub.next().await {
                match std::str::from_utf8(&msg.payload) {
                    Ok(text) => {
                        let _ = local.send(Arc::from(text));
                    }
                    Err(_) => tracing::warn!(%patient, "live relay: message not UTF-8 dropped"),
                }
            }
        });
        Subscription {
            task: task.abort_handle(),
            ready,
        }
    }

    async fn announce(&self, patients: Vec<Uuid>) {
        if patients.is_empty() {
            return;
        }
        let body = Announcement {
            instance: self.instance,
            patients,
        };
        let Ok(text) = serde_json::to_string(&body) else {
            return;
        };
        if let Err(e) = self.client.publish(WATCH_SUBJECT, text.into()).await {
            tracing::debug!("live relay: announcement not sent: {e}");
        }
    }
}

/// A patient's subscription for this instance's viewers (see [`Relay::watch`]).
#[derive(Debug)]
pub struct Subscription {
    task: tokio::task::AbortHandle,
    ready: watch::Receiver<bool>,
}

impl Subscription {
    /// Becomes true when the subscription and its announcement have reached NATS.
    pub fn ready(&self) -> watch::Receiver<bool> {
        self.ready.clone()
    }
}

impl Drop for Subscription {
    fn drop(&mut self) {
        // Aborting drops the NATS subscriber, which unsubscribes, and the task's
        // [`Announced`], which stops the announcements.
        self.task.abort();
    }
}

/// Counts a patient as announced while it lives (held by the subscription's task).
struct Announced {
    relay: Arc<Relay>,
    patient: Uuid,
}

impl Announced {
    fn new(relay: Arc<Relay>, patient: Uuid) -> Announced {
        *lock(&relay.announced).entry(patient).or_insert(0) += 1;
        Announced { relay, patient }
    }
}

impl Drop for Announced {
    fn drop(&mut self) {
        let mut map = lock(&self.relay.announced);
        if let Some(n) = map.get_mut(&self.patient) {
            *n -= 1;
            if *n == 0 {
                map.remove(&self.patient);
            }
        }
    }
}

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|p| p.into_inner())
}

async fn publish_task(
    relay: Arc<Relay>,
    mut rx: mpsc::Receiver<(Uuid, String)>,
    mut shutdown: watch::Receiver<bool>,
) {
    loop {
        let (patient, text) = tokio::select! {
            m = rx.recv() => match m {
                Some(m) => m,
                None => return,
            },
            _ = crate::until_shutdown(&mut shutdown) => return,
        };
        // While the connection is down the client would queue (and later deliver stale
        // live data): drop instead.
        if *relay.state.borrow() != RelayState::Connected {
            relay.count_dropped();
            continue;
        }
        match relay
            .client
            .publish(live_subject(patient), text.into())
            .await
        {
            Ok(()) => {
                relay.published.fetch_add(1, Ordering::Relaxed);
            }
            Err(e) => {
                tracing::debug!("live relay: publish failed: {e}");
                relay.count_dropped();
            }
        }
    }
}

/// Listens to other instances' announcements.
async fn interest_task(relay: Arc<Relay>, mut shutdown: watch::Receiver<bool>) {
    let mut sub = match relay.client.subscribe(WATCH_SUBJECT).await {
        Ok(s) => s,
        Err(e) => {
            tracing::error!("live relay: cannot subscribe to {WATCH_SUBJECT}: {e}");
            return;
        }
    };
    loop {
        let msg = tokio::select! {
            m = sub.next() => match m {
                Some(m) => m,
                None => return,
            },
            _ = crate::until_shutdown(&mut shutdown) => return,
        };
        let Ok(a) = serde_json::from_slice::<Announcement>(&msg.payload) else {
            tracing::debug!("live relay: malformed announcement ignored");
            continue;
        };
        if a.instance == relay.instance {
            continue;
        }
        let until = Instant::now() + WATCH_TTL;
        let mut map = lock(&relay.interest);
        for p in a.patients {
            map.insert(p, until);
        }
        map.retain(|_, t| *t > Instant::now());
    }
}

/// Announces this instance's watched patients every [`WATCH_INTERVAL`] and when the
/// connection comes back.
async fn announce_task(relay: Arc<Relay>, mut shutdown: watch::Receiver<bool>) {
    let mut tick = tokio::time::interval(WATCH_INTERVAL);
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    let mut state = relay.state();
    loop {
        tokio::select! {
            _ = tick.tick() => {}
            changed = state.changed() => {
                if changed.is_err() {
                    return;
                }
                if *state.borrow_and_update() != RelayState::Connected {
                    continue;
                }
            }
            _ = crate::until_shutdown(&mut shutdown) => return,
        }
        if *relay.state.borrow() != RelayState::Connected {
            continue;
        }
        let patients: Vec<Uuid> = lock(&relay.announced).keys().copied().collect();
        relay.announce(patients).await;
    }
}
