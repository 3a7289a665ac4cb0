//! Live streams: frames pushed as a camera gives them, poses pulled in frame order as soon as
//! they are computed. A worker thread owns the engine and micro-batches: the frames that
//! arrived while a batch ran are taken together (up to the stream's batch), and the next batch
//! is uploaded and submitted before the last one's poses are read, so decoding, upload,
//! compute and readback of consecutive batches overlap. Behind the camera, it either keeps
//! every frame (latency grows) or drops the oldest waiting ones and runs one batch at a time,
//! so that a frame waits behind at most the batch running when it came.

use crate::data::frame::Frame;
use crate::engine::{Engine, Submitted};
use crate::error::{Error, Result};
use crate::pose::filter::{FilterOptions, PoseFilter};
use crate::pose::Pose;
use std::collections::{BTreeMap, VecDeque};
use std::sync::{mpsc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

#[derive(Clone, Debug, Default)]
pub struct StreamOptions {
    /// Frames per batch at most; None: the engine's capacity.
    pub max_batch: Option<usize>,
    /// Skip the oldest waiting frames when more than a batch wait, instead of posing them all,
    /// and run one batch at a time: a frame waits behind at most the batch running when it
    /// came (without, two overlap and it may wait behind both).
    pub drop_when_behind: bool,
    /// Filter the poses over time (causal: a pose is given before the next frame is seen).
    pub filter: Option<FilterOptions>,
}

/// One frame's pose as the stream gives it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StreamPose {
    /// The frame's index: its place among the frames pushed, from 0.
    pub frame: u64,
    /// The pose: filtered where the stream filters, else the engine's own.
    pub pose: Pose,
    /// The engine's own pose of this frame.
    pub per_frame: Pose,
    /// From the frame's capture (its push, unless given) to its pose being ready.
    pub latency: Duration,
    /// From the frame's capture to its batch going to the engine: the part of `latency` spent
    /// waiting (the rest is the batch's own time).
    pub queued: Duration,
    /// Frames dropped since the pose before this one.
    pub dropped_before: u64,
    /// The size of the batch the frame ran in.
    pub batch: usize,
}

/// What a stream did, from its first push to its end.
#[derive(Clone, Debug, Default)]
pub struct StreamStats {
    /// Frames posed.
    pub frames: u64,
    pub dropped: u64,
    /// From the first frame's capture to the last pose.
    pub seconds: f64,
    /// Each posed frame's latency, in frame order (milliseconds).
    pub latencies_ms: Vec<f64>,
    /// Batches run, by size.
    pub batches: BTreeMap<usize, u64>,
}

impl StreamStats {
    pub fn frames_per_second(&self) -> f64 {
        match self.seconds > 0.0 {
            true => self.frames as f64 / self.seconds,
            false => 0.0,
        }
    }

    /// The latency below which `p` percent of the frames were posed (nearest rank); 0 with
    /// no frame.
    pub fn latency_percentile_ms(&self, p: f64) -> f64 {
        let mut sorted = self.latencies_ms.clone();
        sorted.sort_by(f64::total_cmp);
        crate::pose::metrics::percentile(&sorted, p / 100.0)
    }
}

struct Arrival {
    frame: Frame,
    captured: Instant,
}

/// What a frame carries to its pose.
struct Ticket {
    index: u64,
    captured: Instant,
    dropped_before: u64,
}

/// Pushes frames into a stream from another thread (a camera reader). The stream's input ends
/// when the stream is closed and every feeder dropped.
#[derive(Clone)]
pub struct Feeder {
    input: mpsc::Sender<Arrival>,
}

fn ended() -> Error {
    Error::Invalid("the stream has ended (closed, or stopped by an error pulled from it)".into())
}

impl Feeder {
    /// A frame captured now.
    pub fn push(&self, frame: Frame) -> Result<()> {
        self.push_captured(frame, Instant::now())
    }

    /// A frame captured at `captured` (its latency is counted from then).
    pub fn push_captured(&self, frame: Frame, captured: Instant) -> Result<()> {
        (self.input)
            .send(Arrival { frame, captured })
            .map_err(|_| ended())
    }
}

/// What [`Stream::poll`] found.
#[derive(Debug)]
pub enum Polled {
    Pose(Result<StreamPose>),
    NotReady,
    /// The input ended and every pose was pulled.
    End,
}

pub struct Stream {
    feeder: Option<Feeder>,
    /// Behind a mutex so a stream can be shared (`Sync`): one puller at a time.
    poses: Mutex<mpsc::Receiver<Result<StreamPose>>>,
    worker: Option<JoinHandle<(Engine, StreamStats)>>,
}

impl Stream {
    /// Starts a stream on `engine`, which it owns until [`Stream::finish`] gives it back.
    pub fn new(engine: Engine, options: StreamOptions) -> Result<Stream> {
        let filter = match &options.filter {
            Some(o) => Some(PoseFilter::new(o.clone())?),
            None => None,
        };
        let max_batch = match options.max_batch {
            Some(0) => return Err(Error::Invalid("a stream's max batch of 0 frames".into())),
            Some(b) => b.min(engine.capacity()),
            None => engine.capacity(),
        };
        let (input, arrivals) = mpsc::channel();
        let (output, poses) = mpsc::channel();
        let worker = Worker {
            engine,
            arrivals,
            output,
            max_batch,
            drop_when_behind: options.drop_when_behind,
            filter,
            waiting: VecDeque::new(),
            next_index: 0,
            dropped_since_pose: 0,
            stats: StreamStats::default(),
            first_capture: None,
        };
        let worker = std::thread::Builder::new()
            .name("thermalloc-stream".into())
            .spawn(move || worker.run())
            .map_err(|e| Error::Invalid(format!("cannot start the stream's thread: {e}")))?;
        Ok(Stream {
            feeder: Some(Feeder { input }),
            poses: Mutex::new(poses),
            worker: Some(worker),
        })
    }

    /// A frame captured now.
    pub fn push(&self, frame: Frame) -> Result<()> {
        self.feeder.as_ref().ok_or_else(ended)?.push(frame)
    }

    /// A frame captured at `captured`.
    pub fn push_captured(&self, frame: Frame, captured: Instant) -> Result<()> {
        (self.feeder.as_ref().ok_or_else(ended)?).push_captured(frame, captured)
    }

    /// A handle that pushes from another thread.
    pub fn feeder(&self) -> Result<Feeder> {
        self.feeder.clone().ok_or_else(ended)
    }

    /// No more frames from this handle: once every feeder is dropped too, the frames waiting
    /// are posed and [`Stream::pull`] ends.
    pub fn close(&mut self) {
        self.feeder = None;
    }

    fn receiver(&self) -> std::sync::MutexGuard<'_, mpsc::Receiver<Result<StreamPose>>> {
        self.poses.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// The next pose in frame order, waiting for it; None once the input has ended and every
    /// pose was pulled. An error (the engine failed) ends the stream.
    pub fn pull(&self) -> Option<Result<StreamPose>> {
        self.receiver().recv().ok()
    }

    /// The next pose if one is ready now.
    pub fn try_pull(&self) -> Option<Result<StreamPose>> {
        self.receiver().try_recv().ok()
    }

    /// As [`Stream::try_pull`], telling apart a pose not ready yet from the end of the stream.
    pub fn poll(&self) -> Polled {
        match self.receiver().try_recv() {
            Ok(pose) => Polled::Pose(pose),
            Err(mpsc::TryRecvError::Empty) => Polled::NotReady,
            Err(mpsc::TryRecvError::Disconnected) => Polled::End,
        }
    }

    /// The next pose, waiting at most `timeout`.
    pub fn pull_timeout(&self, timeout: Duration) -> Option<Result<StreamPose>> {
        self.receiver().recv_timeout(timeout).ok()
    }

    /// Closes the stream, poses what is still waiting (poses not pulled are discarded) and
    /// gives the engine back with what the stream did.
    pub fn finish(mut self) -> Result<(Engine, StreamStats)> {
        self.close();
        let worker = self
            .worker
            .take()
            .expect("a stream's worker is joined once");
        while self.pull().is_some() {}
        worker
            .join()
            .map_err(|_| Error::Gpu("the stream's worker thread panicked".into()))
    }
}

impl Drop for Stream {
    fn drop(&mut self) {
        self.feeder = None;
        if let Some(worker) = self.worker.take() {
            while self.pull().is_some() {}
            let _ = worker.join();
        }
    }
}

struct Worker {
    engine: Engine,
    arrivals: mpsc::Receiver<Arrival>,
    output: mpsc::Sender<Result<StreamPose>>,
    max_batch: usize,
    drop_when_behind: bool,
    filter: Option<PoseFilter>,
    waiting: VecDeque<(Ticket, Frame)>,
    next_index: u64,
    dropped_since_pose: u64,
    stats: StreamStats,
    first_capture: Option<Instant>,
}

/// A submitted batch, its frames' tickets, and when it was submitted.
struct Running {
    submitted: Submitted,
    tickets: Vec<Ticket>,
    started: Instant,
}

impl Worker {
    fn run(mut self) -> (Engine, StreamStats) {
        if let Err(e) = self.serve() {
            let _ = self.output.send(Err(e));
        }
        (self.engine, self.stats)
    }

    fn arrive(&mut self, arrival: Arrival) {
        self.first_capture.get_or_insert(arrival.captured);
        let ticket = Ticket {
            index: self.next_index,
            captured: arrival.captured,
            dropped_before: 0,
        };
        self.waiting.push_back((ticket, arrival.frame));
        self.next_index += 1;
    }

    /// Takes what has arrived, waiting for a frame only when nothing runs; false once the
    /// input has ended and nothing waits.
    fn gather(&mut self, block: bool) -> bool {
        if block && self.waiting.is_empty() {
            match self.arrivals.recv() {
                Ok(a) => self.arrive(a),
                Err(_) => return false,
            }
        }
        while let Ok(a) = self.arrivals.try_recv() {
            self.arrive(a);
        }
        if self.drop_when_behind {
            while self.waiting.len() > self.max_batch {
                self.waiting.pop_front();
                self.dropped_since_pose += 1;
                self.stats.dropped += 1;
            }
        }
        true
    }

    fn start_batch(&mut self) -> Result<Option<Running>> {
        if self.waiting.is_empty() {
            return Ok(None);
        }
        let count = self.waiting.len().min(self.max_batch);
        let (mut tickets, mut frames): (Vec<Ticket>, Vec<Frame>) =
            self.waiting.drain(..count).unzip();
        let started = Instant::now();
        let (submitted, taken) = self.engine.submit(&frames)?;
        // Frames past the adapter's pixel limit go back to wait for the next batch.
        let back = tickets.drain(taken..).zip(frames.drain(taken..));
        for w in back.rev() {
            self.waiting.push_front(w);
        }
        // A frame's drops are counted from the pose before it.
        if let Some(first) = tickets.first_mut() {
            first.dropped_before = std::mem::take(&mut self.dropped_since_pose);
        }
        Ok(Some(Running {
            submitted,
            tickets,
            started,
        }))
    }

    fn finish_batch(&mut self, running: Running) -> Result<bool> {
        let poses = self.engine.collect(running.submitted)?;
        let batch = running.tickets.len();
        if poses.len() != batch {
            return Err(Error::Gpu(format!(
                "a batch of {batch} frames gave {} poses: every frame's pose was expected",
                poses.len()
            )));
        }
        let started = running.started;
        *self.stats.batches.entry(batch).or_default() += 1;
        for (w, per_frame) in running.tickets.into_iter().zip(poses) {
            let pose = match &mut self.filter {
                Some(f) => f.update(w.index, &per_frame).pose,
                None => per_frame,
            };
            let now = Instant::now();
            let latency = now.saturating_duration_since(w.captured);
            self.stats.frames += 1;
            self.stats.latencies_ms.push(latency.as_secs_f64() * 1e3);
            if let Some(first) = self.first_capture {
                self.stats.seconds = now.saturating_duration_since(first).as_secs_f64();
            }
            let out = StreamPose {
                frame: w.index,
                pose,
                per_frame,
                latency,
                queued: started.saturating_duration_since(w.captured),
                dropped_before: w.dropped_before,
                batch,
            };
            if self.output.send(Ok(out)).is_err() {
                // No one pulls any more: stop.
                return Ok(false);
            }
        }
        Ok(true)
    }

    fn serve(&mut self) -> Result<()> {
        let mut running: Option<Running> = None;
        loop {
            // Dropping behind, a batch is read before the next is gathered, so that a frame
            // waits behind one batch at most (the one running when it came), at the cost of
            // the device idling while the next is decoded and uploaded.
            if self.drop_when_behind {
                if let Some(last) = running.take() {
                    if !self.finish_batch(last)? {
                        return Ok(());
                    }
                }
            }
            let open = self.gather(running.is_none());
            if !open && running.is_none() {
                return Ok(());
            }
            // The next batch goes to the device before the last one's poses are read.
            let next = self.start_batch()?;
            if let Some(last) = running.take() {
                if !self.finish_batch(last)? {
                    return Ok(());
                }
            }
            running = next;
        }
    }
}
