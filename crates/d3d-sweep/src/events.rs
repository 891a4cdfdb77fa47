//! `<out>/sweep.jsonl`: one JSON line per cell event (start, done, failed, skip, ...), each
//! with the sweep's id, appended as the sweep runs; the phases of a cell.

use std::fmt::Display;
use std::fs::OpenOptions;
use std::io::Write as _;
use std::path::{Path, PathBuf};
use std::time::{SystemTime, UNIX_EPOCH};

use anyhow::{Context, Result};

/// One line of `sweep.jsonl`. Reading is lenient (a field an older line lacks takes its
/// default), so logs of earlier sweeps still calibrate.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct EventLine {
    /// Unix time in seconds (ms resolution).
    pub time: f64,
    /// `<pid>@<unix ms>` of the sweep that logged it (None: a line from before the key).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sweep_id: Option<String>,
    /// The cell it is about (`<env>/<dataset>/<label>/seed<S>`), for cell events.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub cell: Option<String>,
    #[serde(flatten)]
    pub event: Event,
}

impl EventLine {
    /// The line's event, None for a line that is not one (another tool's, or cut by a kill).
    pub fn parse(line: &str) -> Option<EventLine> {
        serde_json::from_str(line).ok()
    }
}

/// What happened: the `event` key and its fields.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(tag = "event", rename_all = "snake_case")]
pub enum Event {
    /// A sweep process starts.
    Sweep {
        #[serde(default)]
        config: String,
        #[serde(default)]
        cells: usize,
        #[serde(default)]
        jobs: usize,
        #[serde(default)]
        pid: u32,
    },
    /// A cell is done already.
    Skip,
    /// A cell's phase starts (a child process `pid`); a resumed training continues from the
    /// checkpoint at `from_step`.
    Start {
        phase: Phase,
        #[serde(default, skip_serializing_if = "Option::is_none")]
        pid: Option<u32>,
        #[serde(default)]
        resume: bool,
        #[serde(default, skip_serializing_if = "Option::is_none")]
        from_step: Option<usize>,
        /// Bytes the cell is expected to need.
        #[serde(default, skip_serializing_if = "Option::is_none")]
        mem_estimate: Option<u64>,
    },
    /// A cell's evaluation wrote results that cover the sweep's settings.
    Done {
        #[serde(default)]
        seconds: f64,
    },
    /// A cell's phase failed (`error`: the exit and the log's last error line).
    Failed {
        phase: Phase,
        #[serde(default)]
        seconds: f64,
        #[serde(default)]
        error: String,
        #[serde(default, skip_serializing_if = "Option::is_none")]
        log: Option<String>,
    },
    /// A cell's phase a signal stopped (a training keeps a checkpoint to go on from).
    Stopped {
        phase: Phase,
        #[serde(default)]
        seconds: f64,
    },
    /// The next cell waits until its memory estimate fits beside the running ones.
    WaitMemory {
        #[serde(default)]
        need: u64,
        #[serde(default)]
        reserved: u64,
        #[serde(default)]
        available: Option<u64>,
    },
    /// `--runner slurm` submitted a job array: `cells[i]` is array task i of `job`.
    Submit {
        job: String,
        #[serde(default)]
        script: String,
        #[serde(default)]
        cells: Vec<String>,
    },
    /// The sweep process ends (`stopped`: by a signal, with cells left to run).
    End {
        #[serde(default)]
        failed: usize,
        #[serde(default, skip_serializing_if = "std::ops::Not::not")]
        stopped: bool,
    },
}

/// `<out>/sweep.jsonl`: one JSON object per event, appended.
pub struct EventLog {
    pub(crate) file: std::fs::File,
    pub(crate) path: PathBuf,
    /// `<pid>@<unix ms>` of this sweep process, on every event (`sweep_id`): which sweep
    /// logged a line, when several run side by side into one `out` ([`Calibration`]).
    pub(crate) id: String,
}

impl EventLog {
    pub(crate) fn open(path: &Path) -> Result<Self> {
        let file = OpenOptions::new()
            .create(true)
            .append(true)
            .open(path)
            .with_context(|| format!("cannot open {}", path.display()))?;
        let ms = SystemTime::now()
            .duration_since(UNIX_EPOCH)
            .map_or(0, |d| d.as_millis());
        Ok(Self {
            file,
            path: path.to_path_buf(),
            id: format!("{}@{ms}", std::process::id()),
        })
    }

    /// Appends `event` (of `cell`, where it is a cell's), stamped with the time and this
    /// sweep's id.
    pub fn log(&mut self, cell: Option<&str>, event: Event) -> Result<()> {
        let time = SystemTime::now()
            .duration_since(UNIX_EPOCH)
            .map_or(0.0, |d| d.as_secs_f64());
        let line = EventLine {
            time: (time * 1000.0).round() / 1000.0,
            sweep_id: Some(self.id.clone()),
            cell: cell.map(str::to_string),
            event,
        };
        // through a JSON value: the keys come out sorted, as in the older lines
        let value = serde_json::to_value(&line)?;
        writeln!(self.file, "{value}")
            .with_context(|| format!("cannot write {}", self.path.display()))
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Phase {
    Train,
    Eval,
}

impl Phase {
    pub(crate) fn name(self) -> &'static str {
        match self {
            Phase::Train => "train",
            Phase::Eval => "eval",
        }
    }
}

impl Display for Phase {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}
