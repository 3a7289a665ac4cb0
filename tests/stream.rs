//! Live streams: ffmpeg's rawvideo piped into `thermalloc stream`, pacing, drops, truncation,
//! the library's `Stream`, and `eval --filter` on a synthetic pass.

use crate::common;

use common::*;
use std::io::{BufRead, Read, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::Mutex;
use std::time::{Duration, Instant};
use thermalloc::FrameFile;
use thermalloc::{Backend, Engine, EngineOptions, Stream, StreamOptions};

const W: usize = 64;
const H: usize = 48;
const FRAME_BYTES: usize = W * H * 2;

fn tiny() -> PathBuf {
    fixtures_dir().join("tiny.safetensors")
}

/// A synthetic sequence of `frames` 16-bit PNGs at W×H in `dir/frames`.
fn synth(dir: &Path, frames: usize) -> Vec<PathBuf> {
    let out = thermalloc()
        .args(["synth", "--frames", &frames.to_string(), "--pass", "2"])
        .args([
            "--width",
            &W.to_string(),
            "--height",
            &H.to_string(),
            "--out",
        ])
        .arg(dir)
        .output()
        .unwrap();
    assert_succeeded(&out);
    let mut paths: Vec<PathBuf> = std::fs::read_dir(dir.join("frames"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    paths.sort();
    assert_eq!(paths.len(), frames);
    paths
}

/// What ffmpeg makes of PNG frames: a rawvideo stream in `pix_fmt`.
fn ffmpeg_rawvideo(pattern: &Path, pix_fmt: &str) -> Child {
    Command::new("ffmpeg")
        .args(["-loglevel", "error", "-i"])
        .arg(pattern)
        .args(["-f", "rawvideo", "-pix_fmt", pix_fmt, "-"])
        .stdout(Stdio::piped())
        .spawn()
        .expect("ffmpeg is needed by the stream tests: `bash .ci/setup` installs it")
}

/// The CSV poses `command` (a `thermalloc stream`) writes for what ffmpeg makes of `input`.
fn streamed(mut command: Command, input: &Path, pix_fmt: &str) -> Vec<[f64; 7]> {
    let mut ffmpeg = ffmpeg_rawvideo(input, pix_fmt);
    let out = command
        .stdin(ffmpeg.stdout.take().unwrap())
        .output()
        .unwrap();
    assert!(ffmpeg.wait().unwrap().success());
    assert_succeeded(&out);
    let rows = csv_rows(&String::from_utf8(out.stdout).unwrap());
    rows.into_iter().map(|r| r.1).collect()
}

fn csv_rows(text: &str) -> Vec<(String, [f64; 7])> {
    let mut lines = text.lines();
    assert_eq!(lines.next(), Some("frame,x,y,z,qw,qx,qy,qz"), "{text}");
    lines
        .map(|l| {
            let cols: Vec<&str> = l.split(',').collect();
            assert_eq!(cols.len(), 8, "{l}");
            let v: Vec<f64> = cols[1..].iter().map(|c| c.parse().unwrap()).collect();
            (cols[0].to_string(), v.try_into().unwrap())
        })
        .collect()
}

fn jsonl(text: &str) -> Vec<serde_json::Value> {
    text.lines()
        .map(|l| serde_json::from_str(l).unwrap_or_else(|e| panic!("{l}: {e}")))
        .collect()
}

fn infer_csv(weights: &Path, frames: &[PathBuf]) -> Vec<[f64; 7]> {
    let out = thermalloc()
        .args(["infer", "--weights"])
        .arg(weights)
        .args(frames)
        .output()
        .unwrap();
    assert_succeeded(&out);
    let rows = csv_rows(&String::from_utf8(out.stdout).unwrap());
    rows.into_iter().map(|(_, v)| v).collect()
}

fn stream_command(args: &[&str]) -> Command {
    let mut cmd = thermalloc();
    cmd.args(["stream", "--weights"])
        .arg(tiny())
        .args(["--width", &W.to_string(), "--height", &H.to_string()])
        .args(args);
    cmd
}

fn assert_rows_close(got: &[[f64; 7]], want: &[[f64; 7]]) {
    assert_eq!(got.len(), want.len(), "one pose per frame");
    let errors = pairs(got, want).flat_map(|(g, w)| {
        g.iter()
            .zip(w)
            .map(|(a, b)| (a - b).abs() / b.abs().max(1.0))
    });
    let e = worst(errors);
    assert!(e <= 1e-5, "stream against infer: {e}");
}

#[test]
fn ffmpeg_rawvideo_piped_into_stream_gives_infer_s_poses_in_order() {
    let dir = temp_dir("stream-ffmpeg");
    // Batches of up to 3: full ones and a short last one.
    let frames = synth(&dir, 8);
    let want = infer_csv(&tiny(), &frames);
    for format in ["csv", "jsonl"] {
        let mut ffmpeg = ffmpeg_rawvideo(&dir.join("frames/%06d.png"), "gray16le");
        let out = stream_command(&["--format", format, "--max-batch", "3"])
            .stdin(ffmpeg.stdout.take().unwrap())
            .output()
            .unwrap();
        assert!(ffmpeg.wait().unwrap().success());
        assert_succeeded(&out);
        let text = String::from_utf8(out.stdout).unwrap();
        let got: Vec<[f64; 7]> = match format {
            "csv" => {
                let rows = csv_rows(&text);
                let names: Vec<String> = rows.iter().map(|r| r.0.clone()).collect();
                let indices: Vec<String> = (0..frames.len()).map(|i| i.to_string()).collect();
                assert_eq!(names, indices, "the frame column is the index, in order");
                rows.into_iter().map(|r| r.1).collect()
            }
            _ => {
                let lines = jsonl(&text);
                for (i, l) in lines.iter().enumerate() {
                    assert_eq!(l["frame"], i as u64);
                    assert_eq!(l["dropped_before"], 0);
                    let latency = l["latency_ms"].as_f64().unwrap();
                    assert!(latency > 0.0 && latency < 60e3, "{l}");
                    let batch = l["batch"].as_u64().unwrap();
                    assert!((1..=3).contains(&batch), "{l}");
                }
                let keys = ["x", "y", "z", "qw", "qx", "qy", "qz"];
                (lines.iter())
                    .map(|l| keys.map(|k| l[k].as_f64().unwrap()))
                    .collect()
            }
        };
        assert_rows_close(&got, &want);
    }
}

#[test]
fn a_filtered_stream_gives_infer_s_filtered_poses() {
    // The filter sees each frame as it comes, so live and offline agree.
    let dir = temp_dir("stream-filter");
    let frames = synth(&dir, 9);
    let out = thermalloc()
        .args(["infer", "--filter", "--weights"])
        .arg(tiny())
        .args(&frames)
        .output()
        .unwrap();
    assert_succeeded(&out);
    let want: Vec<[f64; 7]> = (csv_rows(&String::from_utf8(out.stdout).unwrap()).into_iter())
        .map(|r| r.1)
        .collect();
    let command = stream_command(&["--filter", "--max-batch", "4"]);
    let got = streamed(command, &dir.join("frames/%06d.png"), "gray16le");
    assert_rows_close(&got, &want);
    let unfiltered = infer_csv(&tiny(), &frames);
    assert_ne!(got, unfiltered, "the filter changed the poses");
}

#[test]
fn eight_bit_frames_stream_as_gray8() {
    let png = fixtures_dir().join("frames/frame_000_8bit.png");
    let want = infer_csv(&tiny(), std::slice::from_ref(&png));
    let mut command = thermalloc();
    command.args(["stream", "--weights"]).arg(tiny()).args([
        "--width",
        "96",
        "--height",
        "64",
        "--pix-fmt",
        "gray8",
    ]);
    assert_rows_close(&streamed(command, &png, "gray"), &want);
}

/// The raw bytes of PNG frames, as ffmpeg would stream them.
fn raw_frames(paths: &[PathBuf]) -> Vec<Vec<u8>> {
    paths
        .iter()
        .map(|p| {
            let f = thermalloc::Frame::load(p).unwrap();
            let values: Vec<u16> = f.values_f32().map(|v| v as u16).collect();
            values.iter().flat_map(|v| v.to_le_bytes()).collect()
        })
        .collect()
}

/// Runs `thermalloc stream` with `write` feeding its stdin once the engine is built (its
/// "streaming" line), each output line stamped as it arrives.
fn run_stream(
    args: &[&str],
    write: impl FnOnce(&mut dyn Write) + Send + 'static,
) -> (Vec<(Instant, String)>, String, Option<i32>) {
    let mut child = stream_command(args)
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut stdin = child.stdin.take().unwrap();
    let mut errors = std::io::BufReader::new(child.stderr.take().unwrap());
    let mut stderr = String::new();
    errors.read_line(&mut stderr).unwrap();
    let errors = std::thread::spawn(move || {
        errors.read_to_string(&mut stderr).unwrap();
        stderr
    });
    let writer = std::thread::spawn(move || write(&mut stdin));
    let stdout = std::io::BufReader::new(child.stdout.take().unwrap());
    let lines: Vec<(Instant, String)> = stdout
        .lines()
        .map(|l| (Instant::now(), l.unwrap()))
        .collect();
    writer.join().unwrap();
    let stderr = errors.join().unwrap();
    let status = child.wait().unwrap();
    (lines, stderr, status.code())
}

#[test]
fn a_stream_slower_than_the_engine_gets_each_pose_before_the_next_frames() {
    const FRAMES: usize = 7;
    let dir = temp_dir("stream-paced");
    let raw = raw_frames(&synth(&dir, FRAMES));
    let period = Duration::from_millis(400);
    let (sent, send_times) = std::sync::mpsc::channel();
    let (lines, stderr, code) = run_stream(&["--format", "jsonl", "--stats"], move |stdin| {
        let start = Instant::now();
        sent.send(start).unwrap();
        for (i, frame) in raw.iter().enumerate() {
            std::thread::sleep(
                (start + period * i as u32).saturating_duration_since(Instant::now()),
            );
            stdin.write_all(frame).unwrap();
            stdin.flush().unwrap();
        }
    });
    assert_eq!(code, Some(0), "{stderr}");
    assert_eq!(lines.len(), FRAMES, "{stderr}");
    let start = send_times.recv().unwrap();
    for (i, (arrived, line)) in lines.iter().enumerate() {
        let l: serde_json::Value = serde_json::from_str(line).unwrap();
        assert_eq!(l["frame"], i as u64);
        assert_eq!(l["dropped_before"], 0);
        // Written as soon as computed: before frame i + 3 was even sent (the stream lasts 7
        // periods; a 2-core machine running other tests beside it needs the slack), and fast.
        if i + 3 < FRAMES {
            let next_sent = start + period * (i as u32 + 3);
            assert!(
                *arrived < next_sent,
                "pose {i} came after frame {} was sent",
                i + 3
            );
        }
        assert!(l["latency_ms"].as_f64().unwrap() < 3.0 * period.as_secs_f64() * 1e3);
    }
    assert!(stderr.contains("7 frames posed, 0 dropped"), "{stderr}");
}

#[test]
fn a_stream_faster_than_the_engine_drops_when_asked_and_reports_it() {
    let dir = temp_dir("stream-fast");
    let raw = raw_frames(&synth(&dir, 8));
    let frames = 200;
    let args = [
        "--format",
        "jsonl",
        "--stats",
        "--drop-when-behind",
        "--max-batch",
        "2",
    ];
    let (lines, stderr, code) = run_stream(&args, move |stdin| {
        for i in 0..frames {
            stdin.write_all(&raw[i % raw.len()]).unwrap();
        }
    });
    assert_eq!(code, Some(0), "{stderr}");
    let lines: Vec<serde_json::Value> = (lines.iter())
        .map(|(_, l)| serde_json::from_str(l).unwrap())
        .collect();
    let dropped: u64 = lines
        .iter()
        .map(|l| l["dropped_before"].as_u64().unwrap())
        .sum();
    assert!(
        dropped > 0,
        "200 frames at once, 2 a batch: some must be dropped"
    );
    assert_eq!(
        lines.len() as u64 + dropped,
        frames as u64,
        "every frame posed or dropped"
    );
    // In order, each index after the frames dropped before it.
    let mut next = 0;
    for l in &lines {
        next += l["dropped_before"].as_u64().unwrap();
        assert_eq!(l["frame"], next);
        assert!(l["batch"].as_u64().unwrap() <= 2);
        next += 1;
    }
    // Latency stays bounded (the one-batch bound itself is checked on the library's stream,
    // from each pose's instants: a_dropping_stream_waits_behind_one_batch_at_most).
    let worst_latency = worst(lines.iter().map(|l| l["latency_ms"].as_f64().unwrap()));
    assert!(worst_latency < 10e3, "{worst_latency} ms");
    let report = format!("{} frames posed, {dropped} dropped", lines.len());
    assert!(stderr.contains(&report), "{stderr}");
}

#[test]
fn a_truncated_stream_poses_its_whole_frames_then_names_the_offset() {
    let dir = temp_dir("stream-truncated");
    let raw = raw_frames(&synth(&dir, 3));
    let (lines, stderr, code) = run_stream(&[], move |stdin| {
        for frame in &raw {
            stdin.write_all(frame).unwrap();
        }
        stdin.write_all(&raw[0][..100]).unwrap();
    });
    assert_eq!(code, Some(1), "{stderr}");
    assert_eq!(lines.len(), 1 + 3, "the header and the 3 whole frames");
    let offset = format!("a truncated frame at byte offset {}", 3 * FRAME_BYTES);
    assert!(stderr.contains(&offset), "{stderr}");
    assert!(stderr.contains("100 of the 6144 bytes"), "{stderr}");
}

#[test]
fn a_wrong_width_is_named_at_the_end_of_the_stream() {
    let dir = temp_dir("stream-width");
    let raw = raw_frames(&synth(&dir, 5));
    let mut child = thermalloc()
        .args(["stream", "--weights"])
        .arg(tiny())
        .args(["--width", "60", "--height", &H.to_string()])
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    child
        .stdin
        .take()
        .unwrap()
        .write_all(&raw.concat())
        .unwrap();
    let out = child.wait_with_output().unwrap();
    assert_eq!(out.status.code(), Some(1));
    let stderr = String::from_utf8_lossy(&out.stderr);
    // 5 frames of 64×48 are 30720 bytes: 5 of 60×48 (5760 bytes) and 1920 left over.
    assert!(stderr.contains("byte offset 28800"), "{stderr}");
    assert!(stderr.contains("not a whole number of frames"), "{stderr}");
    assert!(stderr.contains("--width"), "{stderr}");
}

/// Frames each stream of [`most_batches_waited_behind`] is pushed: enough that, all kept, they
/// queue several batches deep.
const FRAMES_PUSHED: usize = 40;

/// The most batches that ran while any one frame waited for its own, over a stream of frames
/// pushed far faster than the engine poses them: each pose's batch runs from its capture plus
/// its queued time to its capture plus its latency.
fn most_batches_waited_behind(drop_when_behind: bool) -> (usize, u64) {
    let options = EngineOptions {
        max_batch: 2,
        ..untuned()
    };
    let engine = Engine::new(&tiny(), &options).unwrap();
    let frame = fixture_frames()[0].clone();
    let stream_options = StreamOptions {
        drop_when_behind,
        ..StreamOptions::default()
    };
    let mut stream = Stream::new(engine, stream_options).unwrap();
    let feeder = stream.feeder().unwrap();
    let captured = std::sync::Arc::new(Mutex::new(Vec::new()));
    let stamps = captured.clone();
    let pusher = std::thread::spawn(move || {
        for _ in 0..FRAMES_PUSHED {
            let now = Instant::now();
            stamps.lock().unwrap().push(now);
            feeder.push_captured(frame.clone(), now).unwrap();
            std::thread::sleep(Duration::from_micros(500));
        }
    });
    stream.close();
    let poses: Vec<_> = std::iter::from_fn(|| stream.pull())
        .map(|p| p.unwrap())
        .collect();
    pusher.join().unwrap();
    let (_, stats) = stream.finish().unwrap();
    let captured = captured.lock().unwrap();
    // (capture, batch start, batch end) of each pose.
    let spans: Vec<(Instant, Instant, Instant)> = (poses.iter())
        .map(|p| {
            let at = captured[p.frame as usize];
            (at, at + p.queued, at + p.latency)
        })
        .collect();
    let mut batches: Vec<(Instant, Instant)> = spans.iter().map(|s| (s.1, s.2)).collect();
    batches.sort();
    batches.dedup_by(|a, b| a.0 == b.0);
    let most = (spans.iter())
        .map(|&(at, start, _)| {
            // Batches that started before this frame's and were still running after it came.
            (batches.iter())
                .filter(|&&(s, e)| s < start && e > at)
                .count()
        })
        .max()
        .unwrap();
    (most, stats.dropped)
}

#[test]
fn a_dropping_stream_waits_behind_one_batch_at_most() {
    let (most, dropped) = most_batches_waited_behind(true);
    assert!(
        dropped > 0,
        "{FRAMES_PUSHED} frames at 2 kHz, 2 a batch: some are dropped"
    );
    assert!(most <= 1, "a frame waited behind {most} batches");
    // Keeping every frame, batches overlap and a frame waits behind several.
    let (most, dropped) = most_batches_waited_behind(false);
    assert_eq!(dropped, 0);
    assert!(
        most > 1,
        "keeping every frame, a frame waited behind {most} batches"
    );
}

#[test]
fn the_library_stream_poses_every_frame_in_order_as_infer_does() {
    let frames = fixture_frames();
    for backend in [Backend::Gpu, Backend::Cpu] {
        let options = EngineOptions {
            backend,
            max_batch: 2,
            ..untuned()
        };
        let mut engine = Engine::new(&tiny(), &options).unwrap();
        let want = engine.infer(&frames).unwrap();
        let mut stream = Stream::new(engine, StreamOptions::default()).unwrap();
        let feeder = stream.feeder().unwrap();
        let (pushed, n) = (frames.clone(), frames.len());
        let pusher = std::thread::spawn(move || {
            for f in pushed.into_iter().cycle().take(3 * n) {
                feeder.push(f).unwrap();
            }
        });
        stream.close();
        let got: Vec<_> = std::iter::from_fn(|| stream.pull())
            .map(|p| p.unwrap())
            .collect();
        pusher.join().unwrap();
        assert_eq!(got.len(), 3 * frames.len());
        for (i, p) in got.iter().enumerate() {
            assert_eq!(p.frame, i as u64);
            assert_eq!(p.pose, p.per_frame, "no filter: the engine's own pose");
            assert!(p.batch <= 2);
        }
        let got_poses: Vec<_> = got.iter().map(|p| p.pose).collect();
        let want: Vec<_> = want.iter().cycle().take(got.len()).copied().collect();
        assert_poses_close("stream against infer", &got_poses, &want, 1e-5);
        let (mut engine, stats) = stream.finish().unwrap();
        assert_eq!((stats.frames, stats.dropped), (got.len() as u64, 0));
        let batched: u64 = stats.batches.iter().map(|(size, n)| *size as u64 * n).sum();
        assert_eq!(batched, stats.frames);
        // The engine comes back whole.
        assert_poses_close("after", &engine.infer(&frames).unwrap(), &want[..n], 1e-5);
        // A push after the end is refused with a message.
        let mut closed = Stream::new(engine, StreamOptions::default()).unwrap();
        closed.close();
        let e = closed.push(frames[0].clone()).unwrap_err().to_string();
        assert!(e.contains("ended"), "{e}");
    }
}

#[test]
fn eval_filter_lowers_the_errors_on_a_pass_nothing_was_tuned_on() {
    let dir = temp_dir("eval-filter");
    let pass = dir.join("pass3");
    let out = thermalloc()
        .args([
            "synth", "--frames", "150", "--pass", "3", "--seed", "7", "--out",
        ])
        .arg(&pass)
        .output()
        .unwrap();
    assert_succeeded(&out);
    let out_dir = dir.join("filtered");
    let run = thermalloc()
        .args(["eval", "--filter", "--weights"])
        .arg(fixtures_dir().join("synth-trained.safetensors"))
        .arg("--dataset")
        .arg(&pass)
        .arg("--out")
        .arg(&out_dir)
        .output()
        .unwrap();
    assert_succeeded(&run);
    let text = std::fs::read_to_string(out_dir.join("summary.json")).unwrap();
    let json: serde_json::Value = serde_json::from_str(&text).unwrap();
    let get = |summary: &str, k: &str| json[summary][k].as_f64().unwrap();
    let (mean, rotation) = (
        get("average", "mean_position_m"),
        get("average", "median_rotation_deg"),
    );
    let (raw_mean, raw_rotation) = (
        get("unfiltered", "mean_position_m"),
        get("unfiltered", "median_rotation_deg"),
    );
    // Pass 3, which neither the model (trained on passes 0 and 1, validated on 2) nor the
    // filter's defaults (chosen on pass 2) saw. Measured: 13.3 m → 8.0 m mean position,
    // 7.09° → 6.81° median rotation.
    assert!(
        mean < 0.8 * raw_mean,
        "mean position {mean} m against {raw_mean} m"
    );
    assert!(
        rotation <= raw_rotation,
        "median rotation {rotation}° against {raw_rotation}°"
    );
    // The engine's own poses are kept beside the filtered ones (per_frame.csv), and the
    // unfiltered figures are theirs against the ground truth, computed here.
    let read = |path: &Path| csv_rows(&std::fs::read_to_string(path).unwrap());
    let truth = read(&pass.join("poses.csv"));
    let own = read(&out_dir.join("per_frame.csv"));
    assert_eq!(own.len(), truth.len());
    let (mut position, mut angle) = (Vec::new(), Vec::new());
    for ((frame, p), (truth_frame, t)) in own.iter().zip(&truth) {
        assert!(
            frame.ends_with(truth_frame.as_str()),
            "{frame} against {truth_frame}"
        );
        position.push((0..3).map(|i| (p[i] - t[i]).powi(2)).sum::<f64>().sqrt());
        let norm = |q: &[f64]| q.iter().map(|v| v * v).sum::<f64>().sqrt();
        let dot = (3..7).map(|i| p[i] * t[i]).sum::<f64>() / (norm(&p[3..]) * norm(&t[3..]));
        angle.push(2.0 * dot.abs().min(1.0).acos().to_degrees());
    }
    angle.sort_by(f64::total_cmp);
    let median = (angle[angle.len() / 2 - 1] + angle[angle.len() / 2]) / 2.0;
    let mean_position = position.iter().sum::<f64>() / position.len() as f64;
    approx::assert_relative_eq!(raw_mean, mean_position, max_relative = 1e-5);
    approx::assert_relative_eq!(raw_rotation, median, max_relative = 1e-4);
    // The table prints both.
    let table = String::from_utf8(run.stdout).unwrap();
    assert!(table.contains("(unfiltered)"), "{table}");
}
