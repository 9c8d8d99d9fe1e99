//! A video dataset rewritten with its frames as PNG images in the data files: the same
//! dataset as `fact collect` stores frames, for a dataset's user who would rather not decode
//! video again (and for `fact bench data`, which compares the two).

use std::path::Path;
use std::sync::Arc;

use arrow_array::{ArrayRef, RecordBatch};
use arrow_schema::{Field, Schema};
use serde_json::Value;

use crate::error::io;
use crate::reader::{parquet_files, read_batches};
use crate::{DataError, Dataset, columns, format};

/// Writes `ds` (opened from a dataset whose cameras are, some or all, video) to `dst` with
/// every video camera stored as PNG images: the data files gain one image column per video
/// camera holding the decoded frames `ds` picked, `info.json` calls those features `image`,
/// and `videos/` is left out. Everything else is copied as it is. `dst` must not exist.
pub fn video_to_images(ds: &Dataset, dst: &Path) -> Result<(), DataError> {
    let src = ds.root();
    if dst.exists() {
        return Err(DataError::Dataset {
            path: dst.display().to_string(),
            message: "already exists; choose a new folder for the converted dataset".into(),
        });
    }
    let videos: Vec<(usize, String)> = ds
        .mapping()
        .cameras
        .iter()
        .enumerate()
        .filter(|(_, c)| c.video)
        .map(|(i, c)| (i, c.key.clone()))
        .collect();
    // meta/ as it is, but for info.json's dtypes.
    copy_tree(&src.join(format::META), &dst.join(format::META))?;
    let info_path = format::info_file(src);
    let text = std::fs::read_to_string(&info_path).map_err(io(&info_path))?;
    let mut info: Value = serde_json::from_str(&text).map_err(|e| DataError::Json {
        path: info_path.display().to_string(),
        message: e.to_string(),
    })?;
    for (_, key) in &videos {
        if let Some(f) = info["features"].get_mut(key) {
            f["dtype"] = "image".into();
            if let Some(o) = f.as_object_mut() {
                o.remove("info");
            }
        }
    }
    info["total_videos"] = 0.into();
    let out_info = format::info_file(dst);
    crate::atomic_write(
        &out_info,
        serde_json::to_string_pretty(&info)
            .expect("JSON serialises")
            .as_bytes(),
    )?;
    // The data files, in the reader's order, each row gaining its frames.
    let mut frame = 0usize;
    let data = src.join("data");
    for file in parquet_files(&data)? {
        let rel = file.strip_prefix(src).expect("under the dataset");
        let out = dst.join(rel);
        if let Some(d) = out.parent() {
            std::fs::create_dir_all(d).map_err(io(d))?;
        }
        let mut batches = Vec::new();
        let mut schema = None;
        for b in read_batches(&file)? {
            let mut fields: Vec<Field> =
                b.schema().fields().iter().map(|f| (**f).clone()).collect();
            let mut cols: Vec<ArrayRef> = b.columns().to_vec();
            for (c, key) in &videos {
                let pngs: Vec<&[u8]> = (frame..frame + b.num_rows())
                    .map(|f| ds.png(*c, f))
                    .collect();
                fields.push(Field::new(key, columns::image_type(), true));
                cols.push(columns::images(&pngs));
            }
            frame += b.num_rows();
            let s = Arc::new(Schema::new(fields));
            let batch = RecordBatch::try_new(s.clone(), cols).map_err(|e| DataError::Parquet {
                path: out.display().to_string(),
                message: e.to_string(),
            })?;
            schema = Some(s);
            batches.push(batch);
        }
        if let Some(s) = schema {
            crate::writer::write_parquet(&out, s, &batches)?;
        }
    }
    if frame != ds.len() {
        return Err(DataError::Dataset {
            path: src.display().to_string(),
            message: format!(
                "the data files hold {frame} frames, the dataset {}",
                ds.len()
            ),
        });
    }
    Ok(())
}

/// Copies the folder `from` to `to`, files and subfolders.
fn copy_tree(from: &Path, to: &Path) -> Result<(), DataError> {
    std::fs::create_dir_all(to).map_err(io(to))?;
    for e in std::fs::read_dir(from).map_err(io(from))? {
        let p = e.map_err(io(from))?.path();
        let target = to.join(p.file_name().expect("an entry has a name"));
        if p.is_dir() {
            copy_tree(&p, &target)?;
        } else {
            std::fs::copy(&p, &target).map_err(io(&p))?;
        }
    }
    Ok(())
}
