//! A session's results as the console shows them beyond its stored files:
//! the estimate relit under a light the user picks, and the whole session
//! as one archive. Both read the session on the blocking pool, never on an
//! async worker; the archive is written there as the connection takes it.

use super::process;
use super::{Service, ServiceError};
use crate::config;
use crate::estimator::Appearance;
use crate::light::Light;
use crate::preview;
use crate::session::archive;
use std::io::Write;
use std::sync::Arc;
use tokio::sync::mpsc;

/// A relit image as the console shows it.
pub struct RelitPreview {
    /// 8-bit sRGB PNG, grey or RGB ([`preview::png`]).
    pub png: Vec<u8>,
    /// The value shown as white ([`preview::white_point`]); 0 is black.
    pub white: f32,
}

/// The archive's bytes in order, as the thread writing it sends them; an
/// `Err` last if it could not be finished (the download must then fail,
/// not end as if complete).
pub type ArchiveChunks = mpsc::Receiver<std::io::Result<Vec<u8>>>;

/// What one download holds in memory at most: this many chunks of
/// [`CHUNK_BYTES`] waiting for the connection, and the one being filled.
const CHUNKS_IN_FLIGHT: usize = 4;
const CHUNK_BYTES: usize = 256 * 1024;

fn invalid_light(spec: &str, why: impl std::fmt::Display) -> ServiceError {
    ServiceError::Invalid(config::invalid(
        "light",
        format!("{spec:?}"),
        why.to_string(),
    ))
}

impl Service {
    /// The estimate stored in material session `id` relit under the light
    /// `spec` (`light`'s syntax: `uniform`, `line:...`, `disc:...`,
    /// `point:...`; not `image:`, which reads a file): its subsurface light,
    /// in the units of the light it was fitted to, 1 on the lit pixels.
    pub async fn relight(
        self: &Arc<Self>,
        id: &str,
        spec: &str,
    ) -> Result<RelitPreview, ServiceError> {
        let light: Light = spec.parse().map_err(|e| invalid_light(spec, e))?;
        if matches!(light, Light::Image(_)) {
            return Err(invalid_light(
                spec,
                "an image light is read from a file; here: uniform, line, disc or point",
            ));
        }
        let (id, spec) = (id.to_string(), spec.to_string());
        self.on_storage(move |svc| {
            let session = svc.open_session(&id)?;
            let estimate =
                process::read_estimate(&session).map_err(|e| ServiceError::NotFinished {
                    id: id.clone(),
                    why: format!("it holds no estimate to relight: {e}"),
                })?;
            let (w, h) = (estimate.models[0].width(), estimate.models[0].height());
            let lights = light.planes(w, h).map_err(|e| invalid_light(&spec, e))?;
            let images = estimate
                .relight(&lights, Appearance::Subsurface)
                .map_err(|e| ServiceError::Internal(format!("session {id}: {e}")))?;
            let white = preview::white_point(&images);
            let png = preview::png(&images, white)
                .map_err(|e| ServiceError::Internal(format!("session {id}: {e}")))?;
            Ok(RelitPreview { png, white })
        })
        .await
    }

    /// Session `id` as one tar archive ([`archive::write_tar`]), written on
    /// the blocking pool while the caller sends it on: a slow client slows
    /// the writer, a gone one stops it.
    pub async fn session_archive(
        self: &Arc<Self>,
        id: &str,
    ) -> Result<ArchiveChunks, ServiceError> {
        let id = id.to_string();
        let session = self.on_storage(move |svc| svc.open_session(&id)).await?;
        let (tx, rx) = mpsc::channel(CHUNKS_IN_FLIGHT);
        tokio::task::spawn_blocking(move || {
            let out = ChunkSender {
                tx: tx.clone(),
                chunk: Vec::with_capacity(CHUNK_BYTES),
            };
            let written = archive::write_tar(&session, out)
                .map_err(|e| e.to_string())
                .and_then(|mut out| out.flush().map_err(|e| e.to_string()));
            if let Err(why) = written {
                // Also what a client that went away leads to.
                tracing::info!(session = %session.id(), error = %why, "session archive not completed");
                let _ = tx.blocking_send(Err(std::io::Error::other(why)));
            }
        });
        Ok(rx)
    }
}

/// A writer that sends what it is given on, a chunk at a time, waiting
/// while the channel is full.
struct ChunkSender {
    tx: mpsc::Sender<std::io::Result<Vec<u8>>>,
    chunk: Vec<u8>,
}

impl Write for ChunkSender {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        let n = buf.len().min(CHUNK_BYTES - self.chunk.len());
        self.chunk.extend_from_slice(&buf[..n]);
        if self.chunk.len() == CHUNK_BYTES {
            self.flush()?;
        }
        Ok(n)
    }

    fn flush(&mut self) -> std::io::Result<()> {
        if self.chunk.is_empty() {
            return Ok(());
        }
        let full = std::mem::replace(&mut self.chunk, Vec::with_capacity(CHUNK_BYTES));
        self.tx.blocking_send(Ok(full)).map_err(|_| {
            std::io::Error::new(
                std::io::ErrorKind::BrokenPipe,
                "the client stopped reading the archive",
            )
        })
    }
}
