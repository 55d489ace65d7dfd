//! Who may call: an optional shared token, which every request must carry as
//! `authorization: Bearer <token>` (compared in constant time), read from a file or from
//! `HCG_TOKEN`. The same interceptor marks the request's connection as active.

use std::path::Path;
use std::sync::Arc;

use subtle::ConstantTimeEq;
use tonic::{Request, Status};

use super::connection::connection_of;
use super::error::ServiceError;

/// The environment variable a token can come from (a file given by flag wins).
pub const TOKEN_ENV: &str = "HCG_TOKEN";

/// Tokens shorter than this are refused: they could be guessed.
const MIN_TOKEN_LEN: usize = 16;

/// The shared secret clients must present.
#[derive(Clone)]
pub struct Token(Arc<[u8]>);

impl std::fmt::Debug for Token {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("Token(..)")
    }
}

impl Token {
    /// A token from its text; surrounding whitespace (a file's final newline) is dropped.
    pub fn new(text: &str) -> Result<Self, String> {
        let t = text.trim();
        if t.len() < MIN_TOKEN_LEN {
            return Err(format!(
                "the token has {} characters; use at least {MIN_TOKEN_LEN} (e.g. `openssl rand -hex 32`)",
                t.len()
            ));
        }
        if !t.bytes().all(|b| b.is_ascii_graphic()) {
            return Err("the token must be printable ASCII without spaces".into());
        }
        Ok(Self(t.as_bytes().into()))
    }

    /// The token from `file` if given, else from `HCG_TOKEN` if set, else none.
    pub fn load(file: Option<&Path>) -> Result<Option<Self>, String> {
        if let Some(path) = file {
            let text = std::fs::read_to_string(path)
                .map_err(|e| format!("reading the token file {}: {e}", path.display()))?;
            return Self::new(&text)
                .map(Some)
                .map_err(|e| format!("{}: {e}", path.display()));
        }
        match std::env::var(TOKEN_ENV) {
            // Empty counts as unset, as it does for the Python client.
            Ok(text) if !text.trim().is_empty() => Self::new(&text)
                .map(Some)
                .map_err(|e| format!("{TOKEN_ENV}: {e}")),
            _ => Ok(None),
        }
    }

    /// Whether an `authorization` header value presents this token.
    fn admits(&self, header: &[u8]) -> bool {
        let Some(given) = header.strip_prefix(b"Bearer ") else {
            return false;
        };
        // Constant time in the token's content; only a length mismatch returns early.
        given.ct_eq(&self.0).into()
    }
}

/// Checks the token (when the server has one) and marks the connection active.
pub fn check(token: Option<&Token>, req: Request<()>) -> Result<Request<()>, Status> {
    if let Some(conn) = connection_of(&req) {
        conn.activity.touch();
    }
    if let Some(token) = token {
        let header = req.metadata().get("authorization").map(|v| v.as_bytes());
        if !header.is_some_and(|h| token.admits(h)) {
            return Err(ServiceError::Unauthenticated.into());
        }
    }
    Ok(req)
}

#[cfg(test)]
mod tests {
    use super::*;

    const SECRET: &str = "0123456789abcdef0123";

    fn request(auth: Option<&str>) -> Request<()> {
        let mut r = Request::new(());
        if let Some(a) = auth {
            r.metadata_mut().insert("authorization", a.parse().unwrap());
        }
        r
    }

    #[test]
    fn only_the_exact_bearer_token_passes() {
        let t = Token::new(&format!("{SECRET}\n")).unwrap();
        assert!(check(Some(&t), request(Some(&format!("Bearer {SECRET}")))).is_ok());
        for bad in [
            None,
            Some(SECRET),
            Some("Bearer 0123456789abcdef012"),
            Some("Bearer 0123456789abcdef01234"),
            Some("Bearer 0123456789abcdef0124"),
            Some("bearer 0123456789abcdef0123"),
        ] {
            let e = check(Some(&t), request(bad)).unwrap_err();
            assert_eq!(e.code(), tonic::Code::Unauthenticated, "{bad:?}");
            assert!(!e.message().contains(SECRET));
        }
        assert!(check(None, request(None)).is_ok());
    }

    #[test]
    fn short_or_spaced_tokens_are_refused() {
        assert!(Token::new("short").unwrap_err().contains("at least 16"));
        assert!(Token::new("0123456789 abcdef0123").is_err());
        assert_eq!(format!("{:?}", Token::new(SECRET).unwrap()), "Token(..)");
    }
}
