//! DAgger's aggregated data set for phase 1's imitation iterations
//! (`imitation.aggregate`): every labelled observation of every imitation
//! iteration, in memory for sampling and in an append-only file of the run folder
//! (`imitation_data.bin`) for exact resume.
//!
//! The file is a sequence of chunks, one per iteration, each holding the batch's
//! fields one after the other as raw little-endian tensors (frame history if the
//! variant has images, privileged rows, mask, previous action, expert label, GAE
//! return, the expert's dodge flag), every chunk the same size. A checkpoint records the file's length
//! (with the CSVs' lengths); `--resume` cuts the file back to it and reads it in,
//! so a resumed run samples from exactly what the unbroken one held. The file
//! is deleted once PPO has taken over and a checkpoint after the switch exists.

use std::fs::{File, OpenOptions};
use std::io::{Read, Write};
use std::path::{Path, PathBuf};

use tch::{Device, Kind, Tensor};

pub const FILE_NAME: &str = "imitation_data.bin";

/// Shape (after the batch dimension) and kind of each field.
#[derive(Debug, Clone)]
pub struct Fields {
    pub hist: Option<(Vec<i64>, Kind)>,
    pub privileged: i64,
    pub mask: i64,
}

/// The aggregated samples.
pub struct ImitationData {
    path: PathBuf,
    file: File,
    fields: Fields,
    capacity: i64,
    len: i64,
    hist: Option<Tensor>,
    privileged: Tensor,
    mask: Tensor,
    prev: Tensor,
    label: Tensor,
    ret: Tensor,
    dodge: Tensor,
}

/// Labelled observations: one iteration's batch, or a minibatch drawn from the set.
pub struct Minibatch {
    pub hist: Option<Tensor>,
    pub privileged: Tensor,
    pub mask: Tensor,
    pub prev: Tensor,
    /// The expert's action.
    pub label: Tensor,
    /// GAE return (the value head's target).
    pub ret: Tensor,
    /// 1.0 where the expert's action is a dodge, 0.0 where it is gate steering.
    pub dodge: Tensor,
}

fn zeros(capacity: i64, shape: &[i64], kind: Kind) -> Tensor {
    let mut s = vec![capacity];
    s.extend_from_slice(shape);
    Tensor::zeros(s.as_slice(), (kind, Device::Cpu))
}

fn bytes_of(t: &Tensor) -> Vec<u8> {
    let t = t.contiguous();
    let mut out = vec![0u8; t.numel() * t.kind().elt_size_in_bytes()];
    t.copy_data_u8(&mut out, t.numel());
    out
}

impl ImitationData {
    /// A new, empty data set for `capacity` samples (file created, truncated).
    pub fn create(run_dir: &Path, fields: Fields, capacity: i64) -> std::io::Result<Self> {
        let path = run_dir.join(FILE_NAME);
        let file = OpenOptions::new()
            .create(true)
            .write(true)
            .truncate(true)
            .open(&path)?;
        Ok(Self::with_file(path, file, fields, capacity))
    }

    fn with_file(path: PathBuf, file: File, fields: Fields, capacity: i64) -> Self {
        let hist = fields
            .hist
            .as_ref()
            .map(|(shape, kind)| zeros(capacity, shape, *kind));
        Self {
            path,
            file,
            capacity,
            len: 0,
            hist,
            privileged: zeros(capacity, &[fields.privileged], Kind::Float),
            mask: zeros(capacity, &[fields.mask], Kind::Float),
            prev: zeros(capacity, &[3], Kind::Float),
            label: zeros(capacity, &[3], Kind::Float),
            ret: zeros(capacity, &[], Kind::Float),
            dodge: zeros(capacity, &[], Kind::Float),
            fields,
        }
    }

    /// The data set of a resumed run: the file cut back to `bytes` (its length at
    /// the checkpoint) and read in, chunk by chunk of `batch` samples.
    pub fn resume(
        run_dir: &Path,
        fields: Fields,
        capacity: i64,
        batch: i64,
        bytes: u64,
    ) -> anyhow::Result<Self> {
        let path = run_dir.join(FILE_NAME);
        crate::run::Csv::truncate(&path, bytes)?;
        let mut file = OpenOptions::new().read(true).append(true).open(&path)?;
        let mut data = Self::with_file(path.clone(), file.try_clone()?, fields, capacity);
        let per_chunk = data.sample_bytes() * batch as u64;
        anyhow::ensure!(
            bytes.is_multiple_of(per_chunk),
            "{}: {bytes} bytes is not a whole number of {per_chunk}-byte chunks",
            path.display()
        );
        for _ in 0..bytes / per_chunk {
            let mut parts = Vec::new();
            for (shape, kind) in data.layout() {
                let mut s = vec![batch];
                s.extend_from_slice(&shape);
                let n = s.iter().product::<i64>() as usize * kind.elt_size_in_bytes();
                let mut buf = vec![0u8; n];
                file.read_exact(&mut buf)?;
                parts.push(Tensor::from_data_size(&buf, &s, kind));
            }
            data.push_in_memory(&parts);
        }
        Ok(data)
    }

    fn layout(&self) -> Vec<(Vec<i64>, Kind)> {
        let mut v = Vec::new();
        if let Some(h) = &self.fields.hist {
            v.push(h.clone());
        }
        v.push((vec![self.fields.privileged], Kind::Float));
        v.push((vec![self.fields.mask], Kind::Float));
        v.push((vec![3], Kind::Float));
        v.push((vec![3], Kind::Float));
        v.push((vec![], Kind::Float));
        v.push((vec![], Kind::Float));
        v
    }

    fn sample_bytes(&self) -> u64 {
        self.layout()
            .iter()
            .map(|(s, k)| (s.iter().product::<i64>() as usize * k.elt_size_in_bytes()) as u64)
            .sum()
    }

    fn targets(&self) -> Vec<&Tensor> {
        let mut v = Vec::new();
        if let Some(h) = &self.hist {
            v.push(h);
        }
        v.extend([
            &self.privileged,
            &self.mask,
            &self.prev,
            &self.label,
            &self.ret,
            &self.dodge,
        ]);
        v
    }

    fn push_in_memory(&mut self, parts: &[Tensor]) {
        let b = parts[parts.len() - 1].size()[0];
        assert!(
            self.len + b <= self.capacity,
            "imitation data: capacity {} exceeded",
            self.capacity
        );
        let len = self.len;
        for (dst, src) in self.targets().into_iter().zip(parts) {
            dst.narrow(0, len, b).copy_(&src.to_kind(dst.kind()));
        }
        self.len += b;
    }

    /// Appends one iteration's batch (memory and file; the file is flushed to disk
    /// at the next [`Self::sync`]).
    pub fn push(&mut self, batch: &Minibatch) -> std::io::Result<()> {
        let mut parts: Vec<Tensor> = Vec::new();
        if let (Some(h), Some(_)) = (&batch.hist, &self.hist) {
            parts.push(h.shallow_clone());
        }
        for t in [
            &batch.privileged,
            &batch.mask,
            &batch.prev,
            &batch.label,
            &batch.ret,
            &batch.dodge,
        ] {
            parts.push(t.to_kind(Kind::Float));
        }
        for p in &parts {
            self.file.write_all(&bytes_of(p))?;
        }
        self.push_in_memory(&parts);
        Ok(())
    }

    /// fsyncs the file and returns its length (recorded in the checkpoint).
    pub fn sync(&mut self) -> std::io::Result<u64> {
        self.file.flush()?;
        self.file.sync_data()?;
        Ok(self.file.metadata()?.len())
    }

    pub fn len(&self) -> i64 {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// A minibatch of `size` samples drawn uniformly (torch's generator, so seeded).
    pub fn sample(&self, size: i64) -> Minibatch {
        let idx = Tensor::randint(self.len, [size], (Kind::Int64, Device::Cpu));
        let pick = |t: &Tensor| t.narrow(0, 0, self.len).index_select(0, &idx);
        Minibatch {
            hist: self.hist.as_ref().map(pick),
            privileged: pick(&self.privileged),
            mask: pick(&self.mask),
            prev: pick(&self.prev),
            label: pick(&self.label),
            ret: pick(&self.ret),
            dodge: pick(&self.dodge),
        }
    }

    /// Removes the file (PPO has taken over).
    pub fn remove(self) -> std::io::Result<()> {
        drop(self.file);
        match std::fs::remove_file(&self.path) {
            Err(e) if e.kind() != std::io::ErrorKind::NotFound => Err(e),
            _ => Ok(()),
        }
    }
}
