//! A job's progress as Server-Sent Events: first a `status` event with the
//! current snapshot, then every [`JobEvent`] (event name = its `type`), and
//! last an `end` event with the final status, after which the stream closes.
//! A subscriber that falls too far behind gets a fresh `status` instead of
//! the events it missed.

use crate::engine::job::{JobEvent, JobHandle, JobStatus};
use axum::response::sse::{Event, KeepAlive, Sse};
use futures::stream::{self, Stream};
use std::collections::VecDeque;
use std::convert::Infallible;
use std::sync::Arc;
use std::time::Duration;
use tokio::sync::broadcast::error::RecvError;

/// The names events are sent under; the document's `SseEvent` states them
/// from this type.
#[derive(Clone, Copy, Debug, PartialEq, Eq, utoipa::ToSchema)]
#[schema(rename_all = "snake_case")]
pub enum EventName {
    Status,
    State,
    Metering,
    Frame,
    Retry,
    Processed,
    Estimation,
    End,
}

impl EventName {
    fn as_str(self) -> &'static str {
        match self {
            EventName::Status => "status",
            EventName::State => "state",
            EventName::Metering => "metering",
            EventName::Frame => "frame",
            EventName::Retry => "retry",
            EventName::Processed => "processed",
            EventName::Estimation => "estimation",
            EventName::End => "end",
        }
    }
}

/// One event of the stream, as the document describes it.
#[derive(utoipa::ToSchema)]
pub struct SseEvent {
    pub event: EventName,
    /// One JSON object: a `JobStatus` for `status` and `end`, the
    /// `JobEvent` otherwise (`docs/http-api.md`).
    pub data: String,
}

fn status_event(name: EventName, status: &JobStatus) -> Event {
    let name = name.as_str();
    Event::default()
        .event(name)
        .json_data(status)
        .unwrap_or_else(|_| Event::default().event(name).data("{}"))
}

fn job_event(e: &JobEvent) -> Event {
    let name = match e {
        JobEvent::State { .. } => EventName::State,
        JobEvent::Metering { .. } => EventName::Metering,
        JobEvent::Frame { .. } => EventName::Frame,
        JobEvent::Retry { .. } => EventName::Retry,
        JobEvent::Processed { .. } => EventName::Processed,
        JobEvent::Estimation(_) => EventName::Estimation,
        JobEvent::End { status } => return status_event(EventName::End, status),
    }
    .as_str();
    Event::default()
        .event(name)
        .json_data(e)
        .unwrap_or_else(|_| Event::default().event(name).data("{}"))
}

struct Follow {
    job: Arc<JobHandle>,
    rx: tokio::sync::broadcast::Receiver<JobEvent>,
    pending: VecDeque<Event>,
    ended: bool,
}

pub fn events(job: Arc<JobHandle>) -> Sse<impl Stream<Item = Result<Event, Infallible>>> {
    let (rx, snapshot) = job.follow();
    let mut pending = VecDeque::new();
    pending.push_back(status_event(EventName::Status, &snapshot));
    let ended = snapshot.state.is_terminal();
    if ended {
        pending.push_back(status_event(EventName::End, &snapshot));
    }
    let state = Follow {
        job,
        rx,
        pending,
        ended,
    };
    let stream = stream::unfold(state, |mut st| async move {
        loop {
            if let Some(e) = st.pending.pop_front() {
                return Some((Ok(e), st));
            }
            if st.ended {
                return None;
            }
            match st.rx.recv().await {
                Ok(e) => {
                    st.ended = matches!(e, JobEvent::End { .. });
                    st.pending.push_back(job_event(&e));
                }
                Err(RecvError::Lagged(_)) => {
                    let snap = st.job.snapshot();
                    st.pending.push_back(status_event(EventName::Status, &snap));
                    if snap.state.is_terminal() {
                        st.pending.push_back(status_event(EventName::End, &snap));
                        st.ended = true;
                    }
                }
                Err(RecvError::Closed) => {
                    // The job is gone without an `end` (cannot normally happen:
                    // the handle owns the sender). Close with what is known.
                    let snap = st.job.snapshot();
                    st.pending.push_back(status_event(EventName::End, &snap));
                    st.ended = true;
                }
            }
        }
    });
    Sse::new(stream).keep_alive(KeepAlive::new().interval(Duration::from_secs(15)))
}
