//! Who may call the guarded routes: the bearer token, or a browser session
//! cookie handed out for it. Secrets are compared in constant time so
//! response timing does not leak how many leading bytes a guess got right.

use super::error::ApiError;
use axum::http::{header, HeaderMap, StatusCode};
use serde::Deserialize;
use std::collections::VecDeque;
use std::io::Read;
use std::sync::{Mutex, MutexGuard, PoisonError};
use utoipa::ToSchema;

/// Equal length and equal bytes, examining every byte whatever the result.
/// (The length itself is not secret: tokens have a documented minimum.)
pub fn constant_time_eq(a: &[u8], b: &[u8]) -> bool {
    if a.len() != b.len() {
        return false;
    }
    let diff = a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y));
    // Keep the optimiser from turning the fold into an early exit.
    std::hint::black_box(diff) == 0
}

/// The cookie a browser page authenticates with instead of the token
/// (`POST /v1/login`): an `EventSource` cannot set headers, and a token in
/// a URL ends up in histories and logs.
pub const SESSION_COOKIE: &str = "scatterscan_session";

/// Browser sessions kept at once; a login past it ends the oldest, so
/// logins cannot grow the daemon's memory.
const MAX_SESSIONS: usize = 64;

/// A login: the configured token, presented once.
#[derive(Debug, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct LoginRequest {
    /// `server.bearer_token`.
    pub token: String,
}

/// Who may call the guarded routes: holders of the configured token, and
/// browsers holding a session cookie a login handed out. Sessions live in
/// memory only, so a restart ends them all.
pub struct Credentials {
    token: Option<String>,
    /// Random session values, oldest first.
    sessions: Mutex<VecDeque<String>>,
}

impl Credentials {
    pub fn new(token: Option<String>) -> Credentials {
        Credentials {
            token,
            sessions: Mutex::new(VecDeque::new()),
        }
    }

    fn sessions(&self) -> MutexGuard<'_, VecDeque<String>> {
        // The list stays consistent whatever panicked while holding it.
        self.sessions.lock().unwrap_or_else(PoisonError::into_inner)
    }

    /// `Ok` when no token is configured, or the request carries it as a
    /// bearer token or carries a live session cookie. Never from the query
    /// string: URLs are logged and shared.
    pub fn check(&self, headers: &HeaderMap) -> Result<(), ApiError> {
        let Some(expected) = &self.token else {
            return Ok(());
        };
        let session = session_cookie(headers);
        if session.is_some_and(|s| self.is_live(s)) {
            return Ok(());
        }
        let Some(value) = headers.get(header::AUTHORIZATION) else {
            return Err(unauthorized(if session.is_some() {
                "the session cookie has ended (logged out, or the daemon restarted): log in again"
            } else {
                "this server needs `Authorization: Bearer <token>`, or a session cookie from \
                 `POST /v1/login`"
            }));
        };
        let presented = value
            .as_bytes()
            .strip_prefix(b"Bearer ")
            .ok_or_else(|| unauthorized("the Authorization header must be `Bearer <token>`"))?;
        if constant_time_eq(presented, expected.as_bytes()) {
            Ok(())
        } else {
            Err(unauthorized("wrong bearer token"))
        }
    }

    /// The `Set-Cookie` value of a new session when `presented` is the
    /// token; `None` when no token is configured (there is nothing to log
    /// in to).
    pub fn login(&self, presented: &str) -> Result<Option<String>, ApiError> {
        let Some(expected) = &self.token else {
            return Ok(None);
        };
        if !constant_time_eq(presented.as_bytes(), expected.as_bytes()) {
            return Err(unauthorized("wrong token"));
        }
        let value = random_session_value()?;
        let mut sessions = self.sessions();
        if sessions.len() == MAX_SESSIONS {
            sessions.pop_front();
        }
        sessions.push_back(value.clone());
        // Not `Secure`: the daemon serves plain HTTP, and a browser would
        // then never send it back.
        Ok(Some(format!(
            "{SESSION_COOKIE}={value}; HttpOnly; SameSite=Strict; Path=/"
        )))
    }

    /// Ends the request's session, if it has one; the `Set-Cookie` value
    /// that makes the browser forget the cookie.
    pub fn logout(&self, headers: &HeaderMap) -> &'static str {
        if let Some(ended) = session_cookie(headers) {
            self.sessions()
                .retain(|s| !constant_time_eq(s.as_bytes(), ended.as_bytes()));
        }
        // The name is `SESSION_COOKIE`'s (a `&'static str` cannot be formatted).
        "scatterscan_session=; HttpOnly; SameSite=Strict; Path=/; Max-Age=0"
    }

    /// Compares with every live session, so the time taken does not say
    /// which one a guess came close to.
    fn is_live(&self, presented: &str) -> bool {
        self.sessions().iter().fold(false, |live, s| {
            live | constant_time_eq(s.as_bytes(), presented.as_bytes())
        })
    }
}

fn unauthorized(message: &str) -> ApiError {
    ApiError::new(StatusCode::UNAUTHORIZED, "unauthorized", message)
}

/// The value of the [`SESSION_COOKIE`] among the request's cookies.
fn session_cookie(headers: &HeaderMap) -> Option<&str> {
    headers
        .get_all(header::COOKIE)
        .iter()
        .filter_map(|v| v.to_str().ok())
        .flat_map(|v| v.split(';'))
        .find_map(|pair| {
            let (name, value) = pair.trim().split_once('=')?;
            (name == SESSION_COOKIE).then_some(value)
        })
}

/// 256 bits from the kernel's generator (the daemon runs on Linux only),
/// as hex: unguessable, and unrelated to the token (a stolen cookie does
/// not reveal it).
fn random_session_value() -> Result<String, ApiError> {
    let mut bytes = [0u8; 32];
    std::fs::File::open("/dev/urandom")
        .and_then(|mut random| random.read_exact(&mut bytes))
        .map_err(|e| ApiError::internal(format!("no random bytes for a session: {e}")))?;
    Ok(bytes.iter().map(|b| format!("{b:02x}")).collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    const TOKEN: &str = "0123456789abcdef";

    fn with(name: header::HeaderName, value: &str) -> HeaderMap {
        HeaderMap::from_iter([(name, value.parse().unwrap())])
    }

    #[test]
    fn tokens_must_match_exactly() {
        assert!(constant_time_eq(b"abcdef", b"abcdef"));
        assert!(!constant_time_eq(b"abcdef", b"abcdeg"));
        assert!(!constant_time_eq(b"abcdef", b"abcde"));
        assert!(Credentials::new(None).check(&HeaderMap::new()).is_ok());
        let c = Credentials::new(Some(TOKEN.into()));
        assert_eq!(
            c.check(&HeaderMap::new()).unwrap_err().status,
            StatusCode::UNAUTHORIZED
        );
        let bearer = |v: &str| c.check(&with(header::AUTHORIZATION, v));
        assert!(bearer("Bearer 0123456789abcdeX").is_err());
        assert!(bearer("Bearer 0123456789abcdef").is_ok());
        assert!(bearer("Basic 0123456789abcdef").is_err());
    }

    #[test]
    fn a_login_hands_out_a_cookie_that_is_not_the_token_and_ends_at_logout() {
        let c = Credentials::new(Some(TOKEN.into()));
        assert_eq!(
            c.login("wrong").unwrap_err().status,
            StatusCode::UNAUTHORIZED
        );
        let set_cookie = c.login(TOKEN).unwrap().unwrap();
        assert!(!set_cookie.contains(TOKEN), "{set_cookie}");
        assert!(
            set_cookie.ends_with("; HttpOnly; SameSite=Strict; Path=/"),
            "{set_cookie}"
        );
        let pair = set_cookie.split(';').next().unwrap();
        let cookie = with(header::COOKIE, &format!("other=1; {pair}"));
        assert!(c.check(&cookie).is_ok());
        assert!(c
            .check(&with(header::COOKIE, "scatterscan_session=00"))
            .is_err());
        assert!(Credentials::new(Some(TOKEN.into())).check(&cookie).is_err());
        assert!(c.logout(&cookie).contains("Max-Age=0"));
        assert!(c.check(&cookie).is_err());
    }

    #[test]
    fn sessions_are_bounded_and_the_oldest_ends_first() {
        let c = Credentials::new(Some(TOKEN.into()));
        let cookie = |set: String| with(header::COOKIE, set.split(';').next().unwrap());
        let first = cookie(c.login(TOKEN).unwrap().unwrap());
        let second = cookie(c.login(TOKEN).unwrap().unwrap());
        assert_ne!(first, second);
        for _ in 2..MAX_SESSIONS {
            c.login(TOKEN).unwrap();
        }
        assert!(c.check(&first).is_ok());
        c.login(TOKEN).unwrap();
        assert!(c.check(&first).is_err());
        assert!(c.check(&second).is_ok());
    }
}
