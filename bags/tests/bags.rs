//! The writer and reader against each other, and the reader against
//! truncated and corrupted files (proptest): every complete chunk, typed
//! errors, never a panic or a hang.

use std::path::Path;

use proptest::prelude::*;
use visdyn_bags::dataset::{DatasetOptions, WindowReader};
use visdyn_bags::reader::{McapFileReader, ReaderOptions};
use visdyn_bags::{BagReader, BagWriter, Compression, FileEnd, TopicInfo, WriterOptions};
use visdyn_msgs::{
    builtin_interfaces::Time, cdr, geometry_msgs, msg, sensor_msgs, std_msgs, topics,
};

/// A scratch folder of this test process (`tempfile`: removed when dropped,
/// so the suite leaves nothing in the temp folder); the bag goes in `path()`.
fn tmp(name: &str) -> tempfile::TempDir {
    tempfile::Builder::new()
        .prefix(&format!("visdyn_bags_{name}_"))
        .tempdir()
        .unwrap()
}

fn header(nanos: u64) -> std_msgs::Header {
    std_msgs::Header {
        stamp: Time {
            sec: (nanos / 1_000_000_000) as i32,
            nanosec: (nanos % 1_000_000_000) as u32,
        },
        frame_id: "world".into(),
    }
}

fn image(nanos: u64, fill: u8) -> sensor_msgs::Image {
    sensor_msgs::Image {
        header: header(nanos),
        height: 8,
        width: 8,
        encoding: "rgb8".into(),
        step: 24,
        data: vec![fill; 8 * 24],
        ..Default::default()
    }
}

fn truth(nanos: u64, x: f64) -> (msg::ProjectileArray, msg::Gate) {
    let p = msg::Projectile {
        projectile_id: 1,
        relative_position: geometry_msgs::Vector3 { x, y: 1.0, z: 0.0 },
        distance: (x * x + 1.0).sqrt(),
        radius: 0.1,
        ..Default::default()
    };
    let arr = msg::ProjectileArray {
        header: header(nanos),
        max_projectiles: 3,
        projectiles: vec![p],
    };
    let mut g = msg::Gate {
        header: header(nanos),
        gate_count: 3,
        distance: 2.0,
        opening_width: 1.0,
        opening_height: 1.0,
        ..Default::default()
    };
    g.pose.orientation.w = 1.0;
    g.relative_position.x = 2.0;
    (arr, g)
}

/// A small episode: RESET, then per step truth, image, target; returns the
/// bag dir and the messages written (topic, bytes).
fn write_episode(dir: &Path, steps: u64, opts: WriterOptions) -> Vec<(String, Vec<u8>)> {
    let mut w = BagWriter::create(dir, opts).unwrap();
    let ids: Vec<_> = [
        topics::EPISODE,
        topics::PROJECTILES,
        topics::TARGET_GATE,
        topics::CAMERA_IMAGE,
        topics::VELOCITY_TARGET,
    ]
    .iter()
    .map(|t| w.add_topic(TopicInfo::of(t)).unwrap())
    .collect();
    let mut written = Vec::new();
    let mut put = |w: &mut BagWriter, i: usize, t: u64, bytes: Vec<u8>| {
        w.write(ids[i], t, t, &bytes).unwrap();
        written.push((w.topics()[ids[i].0].name.clone(), bytes));
    };
    let reset = msg::EpisodeEvent {
        header: header(1_000_000_000),
        event: msg::EpisodeEvent::RESET,
        episode_seed: 7,
        episode_index: 2,
        ..Default::default()
    };
    put(&mut w, 0, 1_000_000_000, cdr::encode(&reset).unwrap());
    for k in 0..steps {
        let t = 1_000_000_000 + (k + 1) * 33_333_333;
        let (p, g) = truth(t, k as f64);
        put(&mut w, 1, t, cdr::encode(&p).unwrap());
        put(&mut w, 2, t + 1, cdr::encode(&g).unwrap());
        put(&mut w, 3, t + 2, cdr::encode(&image(t, k as u8)).unwrap());
        let mut v = geometry_msgs::TwistStamped {
            header: header(t),
            ..Default::default()
        };
        v.twist.linear.x = k as f64 * 0.1;
        put(&mut w, 4, t + 3, cdr::encode(&v).unwrap());
    }
    let summary = w.finish().unwrap();
    assert_eq!(summary.info.message_count, written.len() as u64);
    written
}

fn small_chunks(compression: Compression) -> WriterOptions {
    WriterOptions {
        compression,
        chunk_size_bytes: 2048,
        ..Default::default()
    }
}

#[test]
fn a_bag_reads_back_every_message_in_order_with_every_compression() {
    for c in [Compression::None, Compression::Lz4, Compression::Zstd] {
        let scratch = tmp(&format!("rt_{c:?}"));
        let dir = scratch.path().join("bag");
        let written = write_episode(&dir, 20, small_chunks(c));
        let mut reader = BagReader::open(&dir).unwrap();
        let read: Vec<_> = reader
            .by_ref()
            .map(|m| {
                let m = m.unwrap();
                assert!(m.check_known().unwrap().is_ok());
                (m.topic().to_string(), m.data.to_vec())
            })
            .collect();
        assert_eq!(read, written, "{c:?}");
        assert!(reader.complete());
        let meta = visdyn_bags::reader::read_metadata(&dir).unwrap();
        let info = meta.rosbag2_bagfile_information;
        assert_eq!(info.storage_identifier, "mcap");
        assert_eq!(info.relative_file_paths.len(), 1);
        assert!(info.relative_file_paths[0].ends_with("_0.mcap"));
        assert_eq!(info.topics_with_message_count.len(), 5);
    }
}

#[test]
fn every_read_thread_count_gives_the_same_messages_and_held_messages_stay_intact() {
    for c in [Compression::None, Compression::Lz4, Compression::Zstd] {
        let scratch = tmp(&format!("threads_{c:?}"));
        let dir = scratch.path().join("bag");
        let written = write_episode(
            &dir,
            40,
            WriterOptions {
                max_file_duration_nanos: Some(300_000_000),
                ..small_chunks(c)
            },
        );
        for read_threads in [0, 1, 2, 3] {
            let options = ReaderOptions {
                read_threads,
                ..Default::default()
            };
            // Every message is kept (its Bytes share a chunk buffer, which
            // must not be reused while a message holds it).
            let held: Vec<_> = BagReader::open_with(&dir, &options)
                .unwrap()
                .map(|m| m.unwrap())
                .collect();
            let read: Vec<_> = held
                .iter()
                .map(|m| (m.topic().to_string(), m.data.to_vec()))
                .collect();
            assert_eq!(read, written, "{c:?}, {read_threads} read threads");
            assert!(held.iter().all(|m| m.check_known().unwrap().is_ok()));
        }
    }
}

#[test]
fn a_bag_split_by_duration_reads_back_in_log_time_order() {
    let scratch = tmp("split");
    let dir = scratch.path().join("bag");
    let written = write_episode(
        &dir,
        30,
        WriterOptions {
            max_file_duration_nanos: Some(200_000_000),
            ..small_chunks(Compression::Zstd)
        },
    );
    let files = visdyn_bags::reader::bag_files(&dir).unwrap();
    assert!(files.len() >= 4, "{files:?}");
    let read: Vec<_> = BagReader::open(&dir)
        .unwrap()
        .map(|m| {
            let m = m.unwrap();
            (m.topic().to_string(), m.data.to_vec())
        })
        .collect();
    assert_eq!(read, written);
    // Without metadata.yaml (a recorder that died) the files are found by name.
    std::fs::remove_file(dir.join("metadata.yaml")).unwrap();
    assert_eq!(BagReader::open(&dir).unwrap().count(), written.len());
}

#[test]
fn a_bag_split_by_size_keeps_files_near_the_limit() {
    let scratch = tmp("split_size");
    let dir = scratch.path().join("bag");
    write_episode(
        &dir,
        60,
        WriterOptions {
            max_file_bytes: Some(8 << 10),
            compression: Compression::None,
            chunk_size_bytes: 2048,
            ..Default::default()
        },
    );
    let files = visdyn_bags::reader::bag_files(&dir).unwrap();
    assert!(files.len() >= 3, "{files:?}");
}

#[test]
fn windows_hold_the_last_n_frames_with_the_previous_actions_and_the_newest_truth() {
    let scratch = tmp("windows");
    let dir = scratch.path().join("bag");
    write_episode(&dir, 6, small_chunks(Compression::Lz4));
    let windows: Vec<_> = WindowReader::new(vec![dir.clone()], DatasetOptions::default())
        .map(|w| w.unwrap())
        .collect();
    assert_eq!(windows.len(), 3, "6 frames, N = 4");
    let w = &windows[0];
    assert_eq!(
        (w.height, w.width, w.episode_index, w.episode_seed),
        (8, 8, 2, 7)
    );
    assert_eq!(w.images.len(), 4 * 8 * 8 * 3);
    assert_eq!(w.images[0], 0, "oldest frame first");
    assert_eq!(w.images[3 * 192], 3);
    // Actions before frames 0..3: 0 (episode start), then the targets of frames 0..2.
    let ax: Vec<f32> = w.actions.chunks(3).map(|a| a[0]).collect();
    assert_eq!(ax, [0.0, 0.0, 0.1, 0.2]);
    assert_eq!(w.action_taken, Some([0.3, 0.0, 0.0]));
    assert_eq!(w.privileged.len(), 4 * 9);
    assert_eq!(w.mask, [1.0, 0.0, 0.0, 1.0]);
    assert_eq!(w.privileged[0], 3.0, "projectile x of frame 3");
    assert_eq!(
        &w.privileged[27..36],
        &[2.0, 0.0, 0.0, 0.0, 0.0, 0.0, 2.0, 1.0, 0.0]
    );
    let padded = WindowReader::new(
        vec![dir],
        DatasetOptions {
            pad_start: true,
            ..Default::default()
        },
    )
    .map(|w| w.unwrap())
    .collect::<Vec<_>>();
    assert_eq!(padded.len(), 6);
    assert_eq!(padded[0].frames_valid, 1);
}

#[test]
fn a_window_never_spans_a_reset() {
    let scratch = tmp("reset");
    let dir = scratch.path().join("bag");
    let mut w = BagWriter::create(&dir, small_chunks(Compression::None)).unwrap();
    let ep = w.add_topic(TopicInfo::of(&topics::EPISODE)).unwrap();
    let pr = w.add_topic(TopicInfo::of(&topics::PROJECTILES)).unwrap();
    let ga = w.add_topic(TopicInfo::of(&topics::TARGET_GATE)).unwrap();
    let im = w.add_topic(TopicInfo::of(&topics::CAMERA_IMAGE)).unwrap();
    let mut t = 1_000_000_000u64;
    for episode in 0..2u32 {
        let reset = msg::EpisodeEvent {
            header: header(t),
            event: msg::EpisodeEvent::RESET,
            episode_index: episode,
            ..Default::default()
        };
        w.write(ep, t, t, &cdr::encode(&reset).unwrap()).unwrap();
        for _ in 0..5 {
            t += 33_000_000;
            let (p, g) = truth(t, 1.0);
            w.write(pr, t, t, &cdr::encode(&p).unwrap()).unwrap();
            w.write(ga, t, t, &cdr::encode(&g).unwrap()).unwrap();
            w.write(im, t, t, &cdr::encode(&image(t, 1)).unwrap())
                .unwrap();
        }
    }
    w.finish().unwrap();
    let windows: Vec<_> = WindowReader::new(vec![dir], DatasetOptions::default())
        .map(|w| w.unwrap())
        .collect();
    // 5 frames per episode, N = 4: 2 windows each, none across the RESET.
    let eps: Vec<u32> = windows.iter().map(|w| w.episode_index).collect();
    assert_eq!(eps, [0, 0, 1, 1]);
}

#[test]
fn the_writer_reports_a_full_disk() {
    // /dev/full accepts the open and fails every write with ENOSPC: make the
    // bag's first file a link to it before the first write creates it.
    let scratch = tmp("full");
    let dir = scratch.path().join("bag");
    let mut w = BagWriter::create(
        &dir,
        WriterOptions {
            chunk_size_bytes: 1024,
            ..Default::default()
        },
    )
    .unwrap();
    let id = w.add_topic(TopicInfo::of(&topics::CAMERA_IMAGE)).unwrap();
    let name = dir.file_name().unwrap().to_string_lossy().into_owned();
    std::os::unix::fs::symlink("/dev/full", dir.join(format!("{name}_0.mcap"))).unwrap();
    let data = cdr::encode(&image(1, 1)).unwrap();
    let mut failed = None;
    for k in 0..100u64 {
        if let Err(e) = w.write(id, k, k, &data) {
            failed = Some(e);
            break;
        }
    }
    let err = match failed {
        Some(e) => {
            assert!(
                w.write(id, 1, 1, &data).is_err(),
                "a failed writer stays failed"
            );
            e
        }
        None => w.finish().expect_err("finish on a full disk must fail"),
    };
    let text = format!("{err}");
    assert!(text.contains("No space left"), "{text}");
}

fn file_bytes() -> Vec<u8> {
    let scratch = tmp("fuzz_src");
    let dir = scratch.path().join("bag");
    write_episode(&dir, 12, small_chunks(Compression::Zstd));
    std::fs::read(dir.join(format!(
        "{}_0.mcap",
        dir.file_name().unwrap().to_string_lossy()
    )))
    .unwrap()
}

fn read_all(bytes: Vec<u8>) -> (usize, Result<Option<FileEnd>, String>) {
    let mut r = McapFileReader::new(
        "mem".into(),
        std::io::Cursor::new(bytes),
        &ReaderOptions::default(),
    );
    let mut n = 0;
    for m in r.by_ref() {
        match m {
            Ok(m) => {
                // A yielded message is never a partial one (CRC-checked chunk).
                if let Some(r) = m.check_known() {
                    assert!(r.is_ok(), "{r:?}");
                }
                n += 1
            }
            Err(e) => return (n, Err(e.to_string())),
        }
    }
    (n, Ok(r.end().cloned()))
}

#[test]
fn a_complete_file_ends_complete_and_a_cut_one_yields_its_complete_chunks() {
    let bytes = file_bytes();
    let (n, end) = read_all(bytes.clone());
    assert_eq!(n, 1 + 12 * 4);
    assert_eq!(end, Ok(Some(FileEnd::Complete)));
    // Cuts inside the data section: fewer messages, truncated, no error;
    // the count never goes down as the cut moves later.
    let mut partial = 0;
    let mut last = 0;
    for k in 1..40 {
        let (m, end) = read_all(bytes[..bytes.len() * k / 40].to_vec());
        assert!(m >= last, "cut {k}/40: {m} < {last}");
        last = m;
        assert!(
            matches!(end, Ok(Some(FileEnd::Truncated { .. }))),
            "{end:?}"
        );
        if m > 0 && m < n {
            partial += 1;
        }
    }
    assert!(partial > 0, "some cut falls inside the chunks");
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 200, .. ProptestConfig::default() })]

    #[test]
    fn any_truncation_yields_a_prefix_and_reports_how_it_ended(cut in 0usize..100_000) {
        let bytes = file_bytes_cached();
        let cut = cut % (bytes.len() + 1);
        let (n, end) = read_all(bytes[..cut].to_vec());
        prop_assert!(n <= 49);
        if cut < bytes.len() {
            // A cut is an early end, or (for the first 8 bytes: the magic) an error.
            let truncated = matches!(end, Ok(Some(FileEnd::Truncated { .. })));
            prop_assert!(end.is_err() || truncated || n == 49, "cut {} gave {:?}", cut, end);
        }
    }

    #[test]
    fn flipped_bytes_give_messages_or_a_typed_error_never_a_panic(
        flips in proptest::collection::vec((0usize..100_000, 1u8..=255), 1..8)
    ) {
        let mut bytes = file_bytes_cached();
        let len = bytes.len();
        for (at, x) in flips {
            bytes[at % len] ^= x;
        }
        let _ = read_all(bytes);
    }
}

fn file_bytes_cached() -> Vec<u8> {
    use std::sync::OnceLock;
    static BYTES: OnceLock<Vec<u8>> = OnceLock::new();
    BYTES.get_or_init(file_bytes).clone()
}

#[test]
fn the_recorded_fake_world_bag_gives_windows_per_episode_with_the_expert_actions() {
    let bag = Path::new(env!("CARGO_MANIFEST_DIR")).join("fake_seed3");
    let mut reader = WindowReader::new(vec![bag], DatasetOptions::default());
    let windows: Vec<_> = reader.by_ref().map(|w| w.unwrap()).collect();
    let stats = reader.stats();
    assert_eq!(stats.frames, 240);
    assert_eq!(stats.frames_without_truth, 0, "truth precedes every frame");
    // 2 episodes of 120 frames, N = 4: 3 warm-up frames each.
    assert_eq!(windows.len(), 240 - 2 * 3);
    let seeds: std::collections::BTreeSet<_> = windows
        .iter()
        .map(|w| (w.episode_index, w.episode_seed))
        .collect();
    assert_eq!(seeds.into_iter().collect::<Vec<_>>(), [(0, 3), (1, 4)]);
    for w in &windows {
        assert_eq!(
            (w.height, w.width, w.images.len()),
            (64, 64, 4 * 64 * 64 * 3)
        );
        assert!(
            w.action_taken.is_some(),
            "each frame has its velocity target"
        );
        assert_eq!(w.mask[3], 1.0, "the gate row is always present");
        assert_eq!(w.privileged.len(), 4 * 9);
    }
    // The actions of a window are the previous frames' targets: the newest
    // frame of window k+1 carries window k's label as the action before it.
    for pair in windows.windows(2) {
        if pair[0].episode_index == pair[1].episode_index {
            let label = pair[0].action_taken.unwrap();
            assert_eq!(&pair[1].actions[9..12], &label[..]);
        }
    }
}
