//! [`Writer`]: what an actor holds, the gRPC or the iceoryx2 writer behind one contract, and
//! the [`PendingSteps`] of each of its environments.

use contracts::{Action, Observation, Transition};

use crate::AckLog;
use crate::arena::ShmFrame;
use crate::grpc::ReplayWriter;
use crate::shm::{ShmTransition, ShmWriter};

/// An actor's writer over either transport.
#[derive(Debug)]
pub enum Writer {
    /// gRPC (any host).
    Grpc(ReplayWriter),
    /// iceoryx2 shared memory (same host as the replay server).
    Iceoryx2(ShmWriter),
}

/// Steps of one environment not sent yet, in the form its writer sends, and the observation the
/// environment is at. gRPC: ordinary transitions. iceoryx2: transitions whose frames are already
/// in the writer's arena, each s the very frame of the step before's s'. An episode is begun at
/// its first observation ([`Writer::begin`]), then each step recorded ([`Writer::record`]).
#[derive(Debug, Default)]
pub struct PendingSteps {
    transitions: Vec<Transition>,
    in_place: Vec<ShmTransition>,
    /// The observation the environment is at (s of the next step), and over iceoryx2 its frame.
    current: Option<(Observation, Option<ShmFrame>)>,
}

impl PendingSteps {
    /// Steps recorded and not sent.
    pub fn len(&self) -> usize {
        self.transitions.len() + self.in_place.len()
    }

    /// True when nothing waits to be sent.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The observation the environment is at: the episode's first, or the last step's s'. None
    /// before [`Writer::begin`] and after an episode's last step.
    pub fn observation(&self) -> Option<&Observation> {
        self.current.as_ref().map(|(o, _)| o)
    }
}

impl Writer {
    /// `observation`'s frame in the arena (iceoryx2: copied once), or None (gRPC).
    fn frame_of(&self, observation: &Observation) -> Option<ShmFrame> {
        match self {
            Writer::Grpc(_) => None,
            Writer::Iceoryx2(w) => {
                let mut frame = w.frame();
                frame.copy_from(&observation.depth);
                Some(frame.freeze())
            }
        }
    }

    /// Begins an episode in `pending` at its first `observation`.
    pub fn begin(&self, pending: &mut PendingSteps, observation: Observation) {
        let frame = self.frame_of(&observation);
        pending.current = Some((observation, frame));
    }

    /// Records one step of `pending`'s episode, from the observation it is at to `next`, which it
    /// is at afterwards. gRPC: s' is copied once (a transition owns both observations). iceoryx2:
    /// `next`'s frame is copied once, into the arena, and s is the previous s' frame itself. A
    /// step that ends the episode ends `pending`'s: [`begin`](Self::begin) the next one.
    ///
    /// # Panics
    /// If no episode was begun.
    pub fn record(&self, pending: &mut PendingSteps, action: Action, reward: f32, next: Observation, terminated: bool, truncated: bool) {
        let (observation, frame) = pending.current.take().expect("Writer::record before Writer::begin (or after the episode's last step)");
        let next_frame = self.frame_of(&next);
        match (frame, &next_frame) {
            (Some(depth), Some(next_depth)) => pending.in_place.push(ShmTransition {
                depth,
                state: observation.state,
                action,
                reward,
                next_depth: next_depth.clone(),
                next_state: next.state,
                terminated,
                truncated,
                is_demo: false,
            }),
            _ => pending.transitions.push(Transition { observation, action, reward, next_observation: next.clone(), terminated, truncated, is_demo: false }),
        }
        if !(terminated || truncated) {
            pending.current = Some((next, next_frame));
        }
    }

    /// Sends the steps `pending` holds as one batch (see [`send`](Self::send)); the episode goes on
    /// from where it was.
    pub async fn send_pending(&mut self, pending: &mut PendingSteps, policy_version: u64) {
        let transitions = std::mem::take(&mut pending.transitions);
        let in_place = std::mem::take(&mut pending.in_place);
        match self {
            Writer::Grpc(w) => w.send(transitions, policy_version).await,
            Writer::Iceoryx2(w) => {
                w.send(transitions, policy_version).await;
                w.send_frames(in_place, policy_version).await;
            }
        }
    }

    /// Queues and sends a batch; waits for acks only when the in-flight window is full.
    pub async fn send(&mut self, transitions: Vec<Transition>, policy_version: u64) {
        match self {
            Writer::Grpc(w) => w.send(transitions, policy_version).await,
            Writer::Iceoryx2(w) => w.send(transitions, policy_version).await,
        }
    }

    /// Waits until every queued batch is acknowledged.
    pub async fn flush(&mut self) {
        match self {
            Writer::Grpc(w) => w.flush().await,
            Writer::Iceoryx2(w) => w.flush().await,
        }
    }

    /// Transitions the server has acknowledged.
    pub fn acked_transitions(&self) -> u64 {
        match self {
            Writer::Grpc(w) => w.acked_transitions(),
            Writer::Iceoryx2(w) => w.acked_transitions(),
        }
    }

    /// Batches waiting for an ack.
    pub fn unacked(&self) -> usize {
        match self {
            Writer::Grpc(w) => w.unacked(),
            Writer::Iceoryx2(w) => w.unacked(),
        }
    }

    /// Records every acknowledged batch in `log` from now on.
    pub fn set_ack_log(&mut self, log: AckLog) {
        match self {
            Writer::Grpc(w) => w.set_ack_log(log),
            Writer::Iceoryx2(w) => w.set_ack_log(log),
        }
    }
}
