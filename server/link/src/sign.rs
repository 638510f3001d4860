//! The server's half of the mutual authentication: every request the server sends an agent
//! is signed with that agent's password.
//!
//! Zenoh's `usrpwd` authenticates the connecting agent to the listening server: a peer without
//! an agent's password cannot join the server, so it cannot publish as a cell. It does not
//! prove the server to the agent. So each request on an agent's `rpc` and `files` queryables
//! carries, as its Zenoh attachment, a counter and a keyed BLAKE2s MAC
//! (key: BLAKE2s of `user:password`) over the agent's nonce, the counter, the key expression
//! and the payload. The agent carries out only a request whose MAC is right and whose counter
//! is above the last it accepted on that key expression: a peer that does not know the password
//! cannot make a cell act, and a recorded request cannot be replayed. The nonce is drawn when
//! the agent starts, so what was signed for an earlier run of the agent is worth nothing.
//!
//! `info` is the one request that needs no signature: it changes nothing, and it is where the
//! server learns the agent's user, nonce and last counters.

use std::collections::HashMap;
use std::path::Path;

use blake2::digest::{KeyInit, Mac as _};
use blake2::{Blake2s256, Blake2sMac256, Digest as _};

use crate::LinkError;

/// Bytes of a request's attachment: the counter (u64 LE) and the MAC.
pub const ATTACHMENT_BYTES: usize = 8 + 32;

fn key_of(user: &str, password: &str) -> [u8; 32] {
    let mut hash = Blake2s256::new();
    hash.update(b"scoopnet-link-v1\0");
    hash.update(user.as_bytes());
    hash.update(b":");
    hash.update(password.as_bytes());
    hash.finalize().into()
}

fn mac(key: &[u8; 32], nonce: u64, counter: u64, key_expr: &str, payload: &[u8]) -> Blake2sMac256 {
    let mut mac = <Blake2sMac256 as KeyInit>::new_from_slice(key).expect("a 32-byte key");
    mac.update(&nonce.to_le_bytes());
    mac.update(&counter.to_le_bytes());
    mac.update(&(key_expr.len() as u64).to_le_bytes());
    mac.update(key_expr.as_bytes());
    mac.update(payload);
    mac
}

/// The server's side, for one agent and one key expression: signs with growing counters.
#[derive(Debug, Clone)]
pub struct Signer {
    key: [u8; 32],
    nonce: u64,
    counter: u64,
}

impl Signer {
    /// Signs for the agent that said `nonce` and last accepted counter `last`.
    pub fn new(user: &str, password: &str, nonce: u64, last: u64) -> Self {
        Self {
            key: key_of(user, password),
            nonce,
            counter: last,
        }
    }

    /// The attachment for `payload` sent to `key_expr`.
    pub fn sign(&mut self, key_expr: &str, payload: &[u8]) -> Vec<u8> {
        // (Saturates rather than wraps: a repeated counter is refused by the agent.)
        self.counter = self.counter.saturating_add(1);
        let tag = mac(&self.key, self.nonce, self.counter, key_expr, payload)
            .finalize()
            .into_bytes();
        let mut out = Vec::with_capacity(ATTACHMENT_BYTES);
        out.extend_from_slice(&self.counter.to_le_bytes());
        out.extend_from_slice(&tag);
        out
    }
}

/// The agent's side: checks each request's attachment, and that its counter grows.
#[derive(Debug)]
pub struct Verifier {
    key: [u8; 32],
    nonce: u64,
    /// The last counter accepted, per key expression.
    last: HashMap<String, u64>,
}

impl Verifier {
    /// A verifier for this agent's credentials, with a fresh random nonce.
    pub fn new(user: &str, password: &str) -> Result<Self, LinkError> {
        let mut nonce = [0u8; 8];
        getrandom::fill(&mut nonce)
            .map_err(|e| LinkError::Config(format!("no OS randomness for the nonce: {e}")))?;
        Ok(Self {
            key: key_of(user, password),
            nonce: u64::from_le_bytes(nonce),
            last: HashMap::new(),
        })
    }

    pub fn nonce(&self) -> u64 {
        self.nonce
    }

    /// The last counter accepted on `key_expr` (0: none yet).
    pub fn last(&self, key_expr: &str) -> u64 {
        self.last.get(key_expr).copied().unwrap_or(0)
    }

    /// Accepts `payload` on `key_expr` if its attachment is a right MAC with a counter above
    /// the last accepted; says why not otherwise.
    pub fn verify(
        &mut self,
        key_expr: &str,
        payload: &[u8],
        attachment: Option<&[u8]>,
    ) -> Result<(), String> {
        let Some(attachment) = attachment.filter(|a| a.len() == ATTACHMENT_BYTES) else {
            return Err("refused: the request is not signed with this cell's password".into());
        };
        let counter = u64::from_le_bytes(attachment[..8].try_into().expect("8 bytes"));
        mac(&self.key, self.nonce, counter, key_expr, payload)
            .verify_slice(&attachment[8..])
            .map_err(|_| {
                "refused: the request's signature is wrong (not this cell's password, or not \
                 for this run of the agent)"
                    .to_owned()
            })?;
        let last = self.last(key_expr);
        if counter <= last {
            return Err(format!(
                "refused: request {counter} is a replay (the last accepted was {last})"
            ));
        }
        self.last.insert(key_expr.to_owned(), counter);
        Ok(())
    }
}

/// Passwords by user: the server's dictionary.
pub type Credentials = HashMap<String, String>;

/// The `user:password` lines of a dictionary file, by user.
pub fn read_dictionary(path: &Path) -> Result<Credentials, LinkError> {
    let text = std::fs::read_to_string(path).map_err(|e| {
        LinkError::Config(format!("reading the dictionary {}: {e}", path.display()))
    })?;
    Ok(text
        .lines()
        .filter_map(|line| line.trim().split_once(':'))
        .map(|(user, password)| (user.to_owned(), password.to_owned()))
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_the_right_password_signs_and_no_request_is_accepted_twice() {
        let mut agent = Verifier::new("cell3", "s3cret").unwrap();
        let key = "scoopnet/cell/3/rpc";
        let mut server = Signer::new("cell3", "s3cret", agent.nonce(), agent.last(key));
        let payload = br#"{"op":"observe"}"#;
        let first = server.sign(key, payload);
        assert_eq!(agent.verify(key, payload, Some(&first)), Ok(()));
        // Replayed: refused.
        let replay = agent.verify(key, payload, Some(&first)).unwrap_err();
        assert!(replay.contains("replay"), "{replay}");
        // Another payload under the same signature, another key expression, no signature,
        // another password, or a signature for an earlier run of the agent: refused.
        let second = server.sign(key, payload);
        let tampered = agent
            .verify(key, br#"{"op":"reset"}"#, Some(&second))
            .unwrap_err();
        assert!(tampered.contains("signature is wrong"), "{tampered}");
        let elsewhere = agent
            .verify("scoopnet/cell/3/files", payload, Some(&second))
            .unwrap_err();
        assert!(elsewhere.contains("signature is wrong"), "{elsewhere}");
        assert!(
            agent
                .verify(key, payload, None)
                .unwrap_err()
                .contains("not signed")
        );
        let mut impostor = Signer::new("cell3", "guess", agent.nonce(), agent.last(key));
        let forged = impostor.sign(key, payload);
        assert!(agent.verify(key, payload, Some(&forged)).is_err());
        let restarted = Verifier::new("cell3", "s3cret").unwrap();
        let mut old = Signer::new("cell3", "s3cret", agent.nonce(), 10);
        let mut restarted = restarted;
        assert!(
            restarted
                .verify(key, payload, Some(&old.sign(key, payload)))
                .is_err()
        );
        // The right signature, still accepted after the refusals.
        assert_eq!(agent.verify(key, payload, Some(&second)), Ok(()));
        assert_eq!(agent.last(key), 2);
    }
}
