//! Test support (not shipped): converts a v3.0 dataset without videos into the v2.1 layout, as
//! lerobot 0.6.1's reference notes describe v2.1 (`shared/reference/lerobot-dataset.md` §9).
#![allow(dead_code, clippy::unwrap_used)]

use std::fs::File;
use std::io::Write;
use std::path::Path;

use arrow_array::RecordBatch;
use covla_data::meta::{DatasetMeta, stat_to_json};
use parquet::arrow::ArrowWriter;
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use parquet::basic::Compression;
use parquet::file::properties::WriterProperties;
use serde_json::{Value, json};

/// Episodes per chunk directory in v2.1 (`chunks_size` counts episodes there).
const CHUNKS_SIZE: usize = 1000;

/// Writes the v2.1 form of the v3.0 dataset at `v30` under `out`: `meta/info.json` (v2.1
/// keys), `meta/tasks.jsonl`, `meta/episodes.jsonl`, `meta/episodes_stats.jsonl` (min, max,
/// mean, std, count per feature), one data parquet per episode,
/// `data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet`, and for AV1 video
/// features one mp4 per episode and camera, `videos/chunk-{episode_chunk:03d}/{video_key}/
/// episode_{episode_index:06d}.mp4`, starting at time 0 (the samples are copied, not re-encoded).
pub fn convert_v30_to_v21(v30: &Path, out: &Path) {
    let meta = DatasetMeta::read(v30).unwrap();
    std::fs::create_dir_all(out.join("meta")).unwrap();

    let mut info = meta.info.raw.clone();
    let obj = info.as_object_mut().unwrap();
    obj.insert("codebase_version".into(), json!("v2.1"));
    obj.remove("data_files_size_in_mb");
    obj.remove("video_files_size_in_mb");
    let episodes = meta.episodes.len();
    obj.insert("total_chunks".into(), json!(episodes.div_ceil(CHUNKS_SIZE)));
    obj.insert("total_videos".into(), json!(episodes * meta.info.video_keys().len()));
    obj.insert("chunks_size".into(), json!(CHUNKS_SIZE));
    obj.insert(
        "data_path".into(),
        json!("data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet"),
    );
    let video_path = if meta.info.video_keys().is_empty() {
        Value::Null
    } else {
        json!("videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4")
    };
    obj.insert("video_path".into(), video_path);
    // The v3.0 converter adds `fps` to non-video features; v2.1 has none there.
    if let Some(features) = obj.get_mut("features").and_then(Value::as_object_mut) {
        for f in features.values_mut() {
            if let Some(f) = f.as_object_mut() {
                f.remove("fps");
            }
        }
    }
    std::fs::write(out.join("meta/info.json"), serde_json::to_string_pretty(&info).unwrap())
        .unwrap();

    let mut tasks = File::create(out.join("meta/tasks.jsonl")).unwrap();
    for (i, t) in &meta.tasks {
        writeln!(tasks, "{}", json!({"task_index": i, "task": t})).unwrap();
    }
    let mut eps = File::create(out.join("meta/episodes.jsonl")).unwrap();
    let mut stats = File::create(out.join("meta/episodes_stats.jsonl")).unwrap();
    for ep in &meta.episodes {
        writeln!(
            eps,
            "{}",
            json!({"episode_index": ep.episode_index, "tasks": ep.tasks, "length": ep.length})
        )
        .unwrap();
        let mut s = serde_json::Map::new();
        for (feat, m) in ep.stats.as_ref().unwrap() {
            let kept: serde_json::Map<String, Value> = ["min", "max", "mean", "std", "count"]
                .iter()
                .map(|k| (k.to_string(), stat_to_json(&m[*k])))
                .collect();
            s.insert(feat.clone(), Value::Object(kept));
        }
        writeln!(stats, "{}", json!({"episode_index": ep.episode_index, "stats": s})).unwrap();
    }

    // One parquet per episode, holding that episode's rows with the v3.0 schema (and its
    // `huggingface` metadata); `index` stays global, as in v2.1.
    let files = covla_data::meta::files_with_ext(&v30.join("data"), "parquet").unwrap();
    assert_eq!(files.len(), 1, "the converter expects one v3.0 data file");
    let builder = ParquetRecordBatchReaderBuilder::try_new(File::open(&files[0]).unwrap()).unwrap();
    let rows_in_file = builder.metadata().file_metadata().num_rows() as usize;
    // One batch holding the whole file, so that episodes can be sliced out by row range.
    let batches: Vec<RecordBatch> =
        builder.with_batch_size(rows_in_file).build().unwrap().map(Result::unwrap).collect();
    assert_eq!(batches.len(), 1);
    let all = &batches[0];
    let schema = all.schema();
    for ep in &meta.episodes {
        let rows = all.slice(ep.dataset_from_index, ep.length);
        let chunk = ep.episode_index as usize / CHUNKS_SIZE;
        let dir = out.join(format!("data/chunk-{chunk:03}"));
        std::fs::create_dir_all(&dir).unwrap();
        let file =
            File::create(dir.join(format!("episode_{:06}.parquet", ep.episode_index))).unwrap();
        let props = WriterProperties::builder().set_compression(Compression::SNAPPY).build();
        let mut w = ArrowWriter::try_new(file, schema.clone(), Some(props)).unwrap();
        w.write(&rows).unwrap();
        w.close().unwrap();
    }

    for key in meta.info.video_keys() {
        for ep in &meta.episodes {
            let src = meta.video_file_path(ep, &key).unwrap();
            let chunk = ep.episode_index as usize / CHUNKS_SIZE;
            let dst = out
                .join(format!("videos/chunk-{chunk:03}/{key}/episode_{:06}.mp4", ep.episode_index));
            let v = &ep.videos[&key];
            split_av1_mp4(&src, &dst, v.from_timestamp, v.to_timestamp);
        }
    }
}

/// Copies the AV1 samples of `src` presented in `[from_s, to_s)` into a new mp4 at `dst` whose
/// first frame is at time 0 (lerobot's v3.0 files start every episode on a keyframe).
fn split_av1_mp4(src: &Path, dst: &Path, from_s: f64, to_s: f64) {
    let bytes = std::fs::read(src).unwrap();
    let mp4 = re_mp4::Mp4::read(std::io::Cursor::new(&bytes), bytes.len() as u64).unwrap();
    let track = mp4.tracks().values().find(|t| t.kind == Some(re_mp4::TrackKind::Video)).unwrap();
    let re_mp4::StsdBoxContent::Av01(av01) = &track.trak(&mp4).mdia.minf.stbl.stsd.contents else {
        panic!("{} is not AV1", src.display());
    };
    // The raw box content is the AV1CodecConfigurationRecord: marker bit and version 1 first.
    let raw = &av01.av1c.raw;
    assert_eq!(raw[0], 0x81, "unexpected av1C record");
    let scale = track.timescale as f64;
    let mut samples: Vec<&re_mp4::Sample> = track
        .samples
        .iter()
        .filter(|s| {
            let t = s.composition_timestamp as f64 / scale;
            t >= from_s - 1e-6 && t < to_s - 1e-6
        })
        .collect();
    samples.sort_by_key(|s| s.composition_timestamp);
    assert!(samples[0].is_sync, "episode of {} does not start on a keyframe", src.display());
    let duration = samples[0].duration as u32;
    let mut w = covla_data::mp4_write::Mp4Writer::create(
        dst,
        usize::from(track.width),
        usize::from(track.height),
        track.timescale as u32,
        duration,
        raw.clone(),
    )
    .unwrap();
    for s in samples {
        let data = &bytes[s.offset as usize..(s.offset + s.size) as usize];
        w.write_sample(data, s.is_sync).unwrap();
    }
    w.finish().unwrap();
}
