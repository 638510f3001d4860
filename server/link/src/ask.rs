//! The server's queries to agents, and which agent answered.
//!
//! Every query goes to all the queryables on its key (`QueryTarget::All`, no consolidation), and
//! each answer names the agent process that sent it by the nonce at the start of its
//! attachment ([`crate::protocol::tag`]). The server keeps to the one agent it connected to:
//! answers from another process on the same key (a second agent started for a cell already
//! served, with the same user, which Zenoh's access control lets through) are set aside and
//! logged, never taken. An agent of another user cannot declare the queryable at all.

use std::collections::BTreeSet;
use std::time::{Duration, Instant};

use scoopnet_world::CellId;
use zenoh::Wait as _;
use zenoh::handlers::FifoChannelHandler;
use zenoh::query::{ConsolidationMode, QueryTarget, Reply};

use crate::protocol::{AgentInfo, tag_nonce, tag_rest};

/// One answer, as received.
pub(crate) struct Answer {
    /// The answering agent's nonce; `None` for an untagged answer (not an agent of this
    /// version).
    pub nonce: Option<u64>,
    /// The attachment after the nonce.
    pub rest: Vec<u8>,
    /// The payload of an answer, or of a Zenoh error reply.
    pub payload: Result<Vec<u8>, Vec<u8>>,
}

impl Answer {
    fn of(reply: &Reply) -> Self {
        match reply.result() {
            Ok(sample) => {
                let attachment = sample
                    .attachment()
                    .map(|a| a.to_bytes().into_owned())
                    .unwrap_or_default();
                Self {
                    nonce: tag_nonce(&attachment),
                    rest: tag_rest(&attachment).to_vec(),
                    payload: Ok(sample.payload().to_bytes().into_owned()),
                }
            }
            Err(e) => Self {
                nonce: None,
                rest: Vec::new(),
                payload: Err(e.payload().to_bytes().into_owned()),
            },
        }
    }
}

/// A query in flight.
pub(crate) struct Asked {
    replies: FifoChannelHandler<Reply>,
    deadline: Instant,
}

/// Asks every queryable on `key_expr`; answers until `timeout` (and a second's grace).
pub(crate) fn ask(
    session: &zenoh::Session,
    key_expr: &str,
    payload: Vec<u8>,
    attachment: Option<Vec<u8>>,
    timeout: Duration,
) -> Result<Asked, String> {
    let mut get = session
        .get(key_expr)
        .payload(payload)
        .target(QueryTarget::All)
        .consolidation(ConsolidationMode::None)
        .timeout(timeout);
    if let Some(attachment) = attachment {
        get = get.attachment(attachment);
    }
    let replies = get.wait().map_err(|e| e.to_string())?;
    Ok(Asked {
        replies,
        deadline: Instant::now() + timeout + Duration::from_secs(1),
    })
}

/// What waiting for the next answer gave.
pub(crate) enum Next {
    Answer(Answer),
    /// Nothing yet; the query is still open.
    Waiting,
    /// Every queryable answered (or the query timed out).
    Ended,
}

impl Asked {
    /// The next answer, waiting at most `wait`.
    pub fn next(&self, wait: Duration) -> Next {
        match self.replies.recv_timeout(wait) {
            Ok(Some(reply)) => Next::Answer(Answer::of(&reply)),
            Ok(None) if Instant::now() < self.deadline => Next::Waiting,
            Ok(None) | Err(_) => Next::Ended,
        }
    }

    /// Every answer, until the query ends.
    pub fn all(self) -> Vec<Answer> {
        let mut answers = Vec::new();
        loop {
            match self.next(Duration::from_millis(50)) {
                Next::Answer(answer) => answers.push(answer),
                Next::Waiting => {}
                Next::Ended => return answers,
            }
        }
    }
}

/// The agents that answered `info`: one per nonce.
pub(crate) fn infos(answers: Vec<Answer>) -> Result<Vec<(u64, AgentInfo)>, String> {
    let mut seen = BTreeSet::new();
    let mut infos = Vec::new();
    let mut errors = Vec::new();
    for answer in answers {
        let parsed = answer
            .payload
            .map_err(|e| format!("the agent failed: {}", String::from_utf8_lossy(&e)))
            .and_then(|bytes| {
                serde_json::from_slice::<crate::protocol::Reply>(&bytes)
                    .map_err(|e| format!("a malformed answer: {e}"))
            });
        match (answer.nonce, parsed) {
            (Some(nonce), Ok(crate::protocol::Reply::Info(info))) => {
                if seen.insert(nonce) {
                    infos.push((nonce, *info));
                }
            }
            (None, Ok(_)) => errors.push("an answer without the agent's tag".to_owned()),
            (_, Ok(other)) => errors.push(format!("unexpected answer {other:?}")),
            (_, Err(e)) => errors.push(e),
        }
    }
    if infos.is_empty() {
        return Err(errors
            .into_iter()
            .next()
            .unwrap_or_else(|| "no answer: the agent went away, or none serves this cell".into()));
    }
    Ok(infos)
}

/// Logs (once per process, at most a few) an agent that answers for `cell` beside the one
/// the server keeps to.
#[derive(Debug, Default)]
pub(crate) struct Strangers {
    seen: BTreeSet<u64>,
}

/// Distinct second agents logged per cell; beyond, they are still refused, silently.
const STRANGERS_LOGGED: usize = 16;

impl Strangers {
    pub fn note(&mut self, cell: CellId, nonce: u64, what: &str) {
        if self.seen.len() < STRANGERS_LOGGED && self.seen.insert(nonce) {
            tracing::warn!(target: "audit", %cell, agent = format!("{nonce:016x}"), what, "a second agent answers for a cell already served: refused (stop it, or give it a cell of its own)");
        }
    }

    pub fn count(&self) -> usize {
        self.seen.len()
    }
}
