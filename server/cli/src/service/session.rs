//! Sessions: an owner for pools that outlives a connection. OpenSession hands out a secret;
//! a call that carries it (metadata `x-hcg-session`) acts for the session from any connection,
//! so a client that reconnects, a proxy that funnels many clients onto one connection, or two
//! channels of one process that share a connection each keep their own pools. Every call with
//! the secret renews it (calls in flight hold it open); a session without a call for its ttl
//! expires, and the housekeeping closes its pools. The table is bounded (`--max-sessions`), and
//! a session holds no envs or memory of its own: its pools are admitted as any other.
//!
//! `Caller` is who a request acts for: its session if it carries one, else its connection.

use std::collections::HashMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use super::connection::{Activity, ConnectionId, ConnectionInfo, Hold};
use super::error::{ServiceError, echo, log_prefix};

/// The call metadata that names a session.
pub const SESSION_HEADER: &str = "x-hcg-session";

/// Random bytes in a session's secret.
const SECRET_RANDOM_BYTES: usize = 16;

/// The shortest ttl a client may ask for: below it, a session would expire between two calls
/// of a client stepping a large pool.
pub const MIN_TTL: Duration = Duration::from_secs(1);

/// How often the housekeeping looks for expired sessions (a quarter of the shortest ttl).
pub const REAP_EVERY: Duration = Duration::from_millis(250);

/// What one server allows of its sessions.
#[derive(Clone, Copy, Debug)]
pub struct SessionLimits {
    pub max_sessions: usize,
    /// The ttl of a session whose OpenSession names none.
    pub default_ttl: Duration,
    /// The longest ttl a client may ask for.
    pub max_ttl: Duration,
}

impl Default for SessionLimits {
    fn default() -> Self {
        Self {
            max_sessions: 256,
            default_ttl: Duration::from_secs(300),
            max_ttl: Duration::from_secs(3600),
        }
    }
}

/// A session's number, as pools record their owner (the secret is kept in the table only).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct SessionId(pub u64);

/// Who owns a pool: the connection that created it, or the session it was created under.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Owner {
    Connection(ConnectionId),
    Session(SessionId),
}

pub struct Session {
    pub id: SessionId,
    secret: String,
    pub ttl: Duration,
    /// Its last call and the calls in flight; closed once it expired or was closed.
    activity: Arc<Activity>,
}

impl Session {
    /// The secret's start, for logs ("sess-" and 8 hex digits): far too few to use it.
    pub fn log_id(&self) -> &str {
        log_prefix(&self.secret)
    }

    pub fn secret(&self) -> &str {
        &self.secret
    }

    fn expired(&self) -> bool {
        self.activity.idle_for().is_some_and(|t| t >= self.ttl)
    }
}

/// A new secret: "sess-" and 32 hex digits from the OS's random source.
fn new_secret() -> Result<String, ServiceError> {
    let mut bytes = [0u8; SECRET_RANDOM_BYTES];
    getrandom::fill(&mut bytes)
        .map_err(|e| ServiceError::Internal(format!("the OS random source failed: {e}")))?;
    let hex: String = bytes.iter().map(|b| format!("{b:02x}")).collect();
    Ok(format!("sess-{hex}"))
}

/// The open sessions of all clients, by secret.
pub struct Sessions {
    open: Mutex<HashMap<String, Arc<Session>>>,
    next: AtomicU64,
    pub limits: SessionLimits,
}

impl Sessions {
    pub fn new(limits: SessionLimits) -> Self {
        Self {
            open: Mutex::default(),
            next: AtomicU64::new(1),
            limits,
        }
    }

    /// The ttl an OpenSession asks for, checked (None: the server's default).
    pub fn ttl(&self, asked_s: Option<f64>) -> Result<Duration, ServiceError> {
        let Some(s) = asked_s else {
            return Ok(self.limits.default_ttl);
        };
        let (min, max) = (MIN_TTL.as_secs_f64(), self.limits.max_ttl.as_secs_f64());
        if !(s.is_finite() && (min..=max).contains(&s)) {
            return Err(ServiceError::invalid(
                "ttl_s",
                format!("{s}: must be {min} to {max} s (this server's --max-session-ttl-s)"),
            ));
        }
        Ok(Duration::from_secs_f64(s))
    }

    /// Opens a session; refused at `--max-sessions` (the caller reaps expired ones first).
    pub fn open(&self, ttl: Duration) -> Result<Arc<Session>, ServiceError> {
        let mut open = self.open.lock().unwrap();
        if open.len() >= self.limits.max_sessions {
            return Err(ServiceError::Exhausted(format!(
                "this server has {} sessions open, its limit (--max-sessions); close sessions \
                 you no longer use (CloseSession), or wait for unused ones to expire",
                open.len()
            )));
        }
        let session = Arc::new(Session {
            id: SessionId(self.next.fetch_add(1, Ordering::Relaxed)),
            secret: new_secret()?,
            ttl,
            activity: Activity::new(),
        });
        open.insert(session.secret.clone(), session.clone());
        Ok(session)
    }

    /// The session whose secret a call carries, renewed and held open until the hold drops;
    /// an unknown or expired one is refused, naming the problem.
    pub fn find(&self, secret: &str) -> Result<(Arc<Session>, Hold), ServiceError> {
        let open = self.open.lock().unwrap();
        // Under the lock the reaper takes: a session found live here cannot expire until the
        // hold drops.
        match open.get(secret).filter(|s| !s.expired()) {
            Some(s) => {
                s.activity.touch();
                Ok((s.clone(), s.activity.hold()))
            }
            None => Err(ServiceError::UnknownSession {
                prefix: echo(log_prefix(secret)),
            }),
        }
    }

    /// Removes the session with this secret (CloseSession); its pools are the caller's to close.
    pub fn close(&self, secret: &str) -> Option<Arc<Session>> {
        let s = self.open.lock().unwrap().remove(secret)?;
        s.activity.mark_closed();
        Some(s)
    }

    /// Removes the sessions past their ttl; their pools are the caller's to close.
    pub fn remove_expired(&self) -> Vec<Arc<Session>> {
        let mut open = self.open.lock().unwrap();
        let gone: Vec<String> = open
            .iter()
            .filter(|(_, s)| s.expired())
            .map(|(k, _)| k.clone())
            .collect();
        let gone: Vec<Arc<Session>> = gone.iter().filter_map(|k| open.remove(k)).collect();
        // Marked under the lock, before any pool is removed: a pool still being built for one
        // of them is then refused at registration instead of left without an owner.
        for s in &gone {
            s.activity.mark_closed();
        }
        gone
    }

    pub fn count(&self) -> usize {
        self.open.lock().unwrap().len()
    }
}

/// Who a request acts for: the session it carries, else its connection (neither for a request
/// made in-process).
pub struct Caller {
    connection: Option<ConnectionInfo>,
    /// The session and a hold that keeps it from expiring while the request runs.
    session: Option<(Arc<Session>, Hold)>,
}

impl Caller {
    /// A request on `connection` carrying `secret` (the `x-hcg-session` value, if any; None
    /// when it was not text).
    pub fn of(
        sessions: &Sessions,
        connection: Option<ConnectionInfo>,
        secret: Option<Option<&str>>,
    ) -> Result<Self, ServiceError> {
        let session = match secret {
            None => None,
            Some(Some(s)) => Some(sessions.find(s)?),
            Some(None) => {
                return Err(ServiceError::UnknownSession {
                    prefix: "(not text)".into(),
                });
            }
        };
        Ok(Self {
            connection,
            session,
        })
    }

    /// Who owns the pools this request creates and may reach.
    pub fn owner(&self) -> Option<Owner> {
        match (&self.session, &self.connection) {
            (Some((s, _)), _) => Some(Owner::Session(s.id)),
            (None, Some(c)) => Some(Owner::Connection(c.id)),
            (None, None) => None,
        }
    }

    pub fn session(&self) -> Option<&Arc<Session>> {
        self.session.as_ref().map(|(s, _)| s)
    }

    pub fn connection(&self) -> Option<&ConnectionInfo> {
        self.connection.as_ref()
    }

    /// Keeps the request's connection from idling out while long work (a build, a rollout)
    /// runs; a session is held by the caller itself.
    pub fn hold_connection(&self) -> Option<Hold> {
        self.connection.as_ref().map(|c| c.activity.hold())
    }

    /// What a pool this request creates holds while it is open: its connection, kept from
    /// idling out. A session's pool holds nothing (the session expires without calls, however
    /// many pools it has, and the connection may go).
    pub fn pool_hold(&self) -> Option<Hold> {
        match self.session {
            Some(_) => None,
            None => self.hold_connection(),
        }
    }

    /// Whether the owner is gone (its connection closed, its session expired or closed): a pool
    /// built for it meanwhile has nobody to use it.
    pub fn owner_gone(&self) -> Option<&'static str> {
        match (&self.session, &self.connection) {
            (Some((s, _)), _) => s
                .activity
                .is_closed()
                .then_some("the session that asked for this pool was closed while it was built"),
            (None, Some(c)) => c
                .activity
                .is_closed()
                .then_some("the connection that asked for this pool closed while it was built"),
            (None, None) => None,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sessions(max: usize) -> Sessions {
        Sessions::new(SessionLimits {
            max_sessions: max,
            default_ttl: Duration::from_secs(60),
            max_ttl: Duration::from_secs(120),
        })
    }

    #[test]
    fn secrets_are_random_and_found_only_whole() {
        let t = sessions(4);
        let a = t.open(Duration::from_secs(5)).unwrap();
        let b = t.open(Duration::from_secs(5)).unwrap();
        assert_ne!(a.secret(), b.secret());
        assert_ne!(a.id, b.id);
        assert!(a.secret().len() == 5 + 32 && a.secret().starts_with("sess-"));
        assert_eq!(a.log_id().len(), 13);
        assert_eq!(t.find(a.secret()).unwrap().0.id, a.id);
        for wrong in [a.log_id(), &a.secret()[..36], "", "sess-"] {
            let e = t.find(wrong).err().expect("refused");
            assert!(matches!(e, ServiceError::UnknownSession { .. }), "{e}");
            assert!(!e.to_string().contains(&a.secret()[13..]), "{e}");
        }
    }

    #[test]
    fn the_table_is_bounded_and_ttls_are_checked() {
        let t = sessions(2);
        let _a = t.open(Duration::from_secs(5)).unwrap();
        let b = t.open(Duration::from_secs(5)).unwrap();
        let e = t.open(Duration::from_secs(5)).err().expect("at the cap");
        assert!(e.to_string().contains("--max-sessions"), "{e}");
        assert!(t.close(b.secret()).is_some() && t.close(b.secret()).is_none());
        assert!(t.find(b.secret()).is_err());
        t.open(Duration::from_secs(5)).unwrap();
        assert_eq!(t.ttl(None).unwrap(), Duration::from_secs(60));
        assert_eq!(t.ttl(Some(1.5)).unwrap(), Duration::from_millis(1500));
        for bad in [0.5, 121.0, f64::NAN, f64::INFINITY, -1.0] {
            let e = t.ttl(Some(bad)).expect_err("refused");
            assert_eq!(e.bad_field().as_deref(), Some("ttl_s"), "{bad}");
        }
    }

    #[test]
    fn an_unused_session_expires_and_a_call_in_flight_holds_it() {
        let t = sessions(4);
        let ttl = Duration::from_millis(1);
        let idle = t.open(ttl).unwrap();
        let busy = t.open(ttl).unwrap();
        let (_, call) = t.find(busy.secret()).unwrap();
        std::thread::sleep(Duration::from_millis(20));
        let gone = t.remove_expired();
        assert_eq!(gone.iter().map(|s| s.id).collect::<Vec<_>>(), [idle.id]);
        assert!(idle.activity.is_closed() && !busy.activity.is_closed());
        assert!(t.find(idle.secret()).is_err());
        drop(call);
        std::thread::sleep(Duration::from_millis(20));
        // Expired, not reaped yet: already refused.
        assert!(t.find(busy.secret()).is_err());
        assert_eq!(t.remove_expired().len(), 1);
        assert_eq!(t.count(), 0);
    }

    #[test]
    fn a_session_owns_what_its_calls_create_whatever_the_connection() {
        let t = sessions(4);
        let s = t.open(Duration::from_secs(60)).unwrap();
        let conn = |id| ConnectionInfo {
            id: ConnectionId(id),
            peer: None,
            activity: Activity::new(),
        };
        let plain = Caller::of(&t, Some(conn(1)), None).unwrap();
        assert_eq!(plain.owner(), Some(Owner::Connection(ConnectionId(1))));
        let on_1 = Caller::of(&t, Some(conn(1)), Some(Some(s.secret()))).unwrap();
        let on_2 = Caller::of(&t, Some(conn(2)), Some(Some(s.secret()))).unwrap();
        assert_eq!(on_1.owner(), Some(Owner::Session(s.id)));
        assert_eq!(on_1.owner(), on_2.owner());
        assert!(on_1.pool_hold().is_none() && plain.pool_hold().is_some());
        assert!(Caller::of(&t, Some(conn(1)), Some(None)).is_err());
        assert!(Caller::of(&t, None, Some(Some("sess-0"))).is_err());
        t.close(s.secret());
        assert!(on_1.owner_gone().is_some() && plain.owner_gone().is_none());
    }
}
