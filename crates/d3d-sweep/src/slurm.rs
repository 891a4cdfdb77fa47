//! The Slurm runner: `d3d sweep --runner slurm` hands the cells that are not done (and not
//! queued or running already) to Slurm as one job array, one array task per cell, and returns;
//! each task runs `d3d sweep --config FILE --cell ID` on its node, which trains the cell (with
//! resume) and evaluates it exactly as the local runner does, into the same cell folder. So a
//! grid can be started on one machine and finished on a cluster, or the other way round, and
//! a preempted or requeued task resumes from its run's last checkpoint.
//!
//! Submissions are `submit` lines of `<out>/sweep.jsonl` (the job id and the cell of each array
//! index); `--status` reads them with `squeue` (and `sacct` where accounting is on) beside what
//! is on disk. The scripts are kept as `<out>/slurm/submit-<unix ms>.sh`, each task's Slurm
//! output as `<out>/slurm/<job>_<index>.out`; the cell's own logs are its `train.log` and
//! `eval.log`, as with the local runner.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::process::Command;

use anyhow::{anyhow, bail, Context, Result};

use crate::cells::*;
use crate::events::*;
use crate::spec::*;

/// The sbatch settings of a submission: the sweep file's `[slurm]` table, each key replaced by
/// its `--runner slurm` flag where one is given.
#[derive(Debug, Clone, Default, PartialEq, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SlurmOptions {
    /// `--partition`.
    pub partition: Option<String>,
    /// `--time` (Slurm's formats: `MM`, `HH:MM:SS`, `D-HH`, ...).
    pub time: Option<String>,
    /// `--cpus-per-task` (default 1: a cell's children run on one core).
    pub cpus_per_task: Option<u32>,
    /// `--mem` (e.g. `4G`).
    pub mem: Option<String>,
    /// `--gpus` per task.
    pub gpus: Option<String>,
    /// `--account`.
    pub account: Option<String>,
    /// More `#SBATCH` flags, split at white space (e.g. `--qos=low --exclude=n1`).
    pub extra: Option<String>,
}

impl SlurmOptions {
    /// `self` with every key `flags` gives replaced.
    pub fn overridden_by(&self, flags: &SlurmOptions) -> SlurmOptions {
        let pick = |a: &Option<String>, b: &Option<String>| b.clone().or_else(|| a.clone());
        SlurmOptions {
            partition: pick(&self.partition, &flags.partition),
            time: pick(&self.time, &flags.time),
            cpus_per_task: flags.cpus_per_task.or(self.cpus_per_task),
            mem: pick(&self.mem, &flags.mem),
            gpus: pick(&self.gpus, &flags.gpus),
            account: pick(&self.account, &flags.account),
            extra: pick(&self.extra, &flags.extra),
        }
    }

    /// The `#SBATCH` lines of these settings.
    fn directives(&self) -> Vec<String> {
        let mut v = vec![format!(
            "--cpus-per-task={}",
            self.cpus_per_task.unwrap_or(1)
        )];
        for (flag, value) in [
            ("partition", &self.partition),
            ("time", &self.time),
            ("mem", &self.mem),
            ("gpus", &self.gpus),
            ("account", &self.account),
        ] {
            if let Some(x) = value {
                v.push(format!("--{flag}={x}"));
            }
        }
        v.extend(
            self.extra
                .iter()
                .flat_map(|e| e.split_whitespace())
                .map(str::to_string),
        );
        v
    }
}

/// `s` quoted for bash.
fn quote(s: &str) -> String {
    format!("'{}'", s.replace('\'', r"'\''"))
}

fn absolute(p: &Path) -> Result<PathBuf> {
    std::path::absolute(p).with_context(|| format!("cannot resolve {}", p.display()))
}

/// The job-array script for `cells` (names): one task per cell, run from `cwd` (where the
/// sweep file's relative paths point), each running `exe sweep --config CONFIG --cell NAME`.
pub(crate) fn script(
    sw: &Sweep,
    cells: &[&str],
    opts: &SlurmOptions,
    exe: &Path,
    config: &Path,
    cwd: &Path,
) -> Result<String> {
    let out = absolute(&sw.out)?;
    let logs = out.join("slurm");
    let name = sw
        .out
        .file_name()
        .map_or("sweep".into(), |n| n.to_string_lossy().into_owned());
    let mut s = String::from("#!/bin/bash\n");
    s.push_str(&format!(
        "# d3d sweep --runner slurm: {} cells of {}\n",
        cells.len(),
        sw.file
    ));
    let mut flags = vec![
        format!("--job-name=d3d-{name}"),
        format!("--array=0-{}", cells.len().saturating_sub(1)),
        format!("--output={}/%A_%a.out", logs.display()),
        format!("--chdir={}", cwd.display()),
        "--ntasks=1".to_string(),
        // a preempted or failed-node task goes back to the queue; its rerun resumes the cell
        "--requeue".to_string(),
    ];
    flags.extend(opts.directives());
    for f in flags {
        s.push_str(&format!("#SBATCH {f}\n"));
    }
    s.push_str("set -euo pipefail\ncells=(\n");
    for c in cells {
        s.push_str(&format!("  {}\n", quote(c)));
    }
    s.push_str(")\n");
    s.push_str(&format!(
        "exec {} sweep --config {} --cell \"${{cells[$SLURM_ARRAY_TASK_ID]}}\"\n",
        quote(&exe.display().to_string()),
        quote(&config.display().to_string())
    ));
    Ok(s)
}

/// A program on PATH, or an error naming the flag.
fn need(program: &str) -> Result<PathBuf> {
    let path = std::env::var_os("PATH").unwrap_or_default();
    std::env::split_paths(&path)
        .map(|d| d.join(program))
        .find(|p| p.is_file())
        .ok_or_else(|| {
            anyhow!("--runner slurm: `{program}` is not on PATH (is this a Slurm login node?)")
        })
}

/// What `sweep.jsonl` and Slurm say of a sweep's cells: one read of the log, one query of
/// Slurm.
struct Submissions {
    /// Cell → the array task of its latest submission, `<job>_<index>`.
    tasks: HashMap<String, String>,
    /// Array task → Slurm's state ([`task_states`]).
    states: HashMap<String, String>,
    /// Cells whose last logged event is a failure → its error.
    failures: HashMap<String, String>,
}

impl Submissions {
    fn read(sw: &Sweep) -> Self {
        let mut tasks = HashMap::new();
        let mut last_failed: HashMap<String, Option<String>> = HashMap::new();
        let text = std::fs::read_to_string(sw.out.join("sweep.jsonl")).unwrap_or_default();
        for e in text.lines().filter_map(EventLine::parse) {
            match (e.cell, e.event) {
                (_, Event::Submit { job, cells, .. }) => {
                    for (i, c) in cells.into_iter().enumerate() {
                        tasks.insert(c, format!("{job}_{i}"));
                    }
                }
                (Some(cell), Event::Failed { error, .. }) => {
                    last_failed.insert(cell, Some(error));
                }
                (Some(cell), _) => {
                    last_failed.insert(cell, None);
                }
                (None, _) => {}
            }
        }
        let mut jobs: Vec<&str> = tasks
            .values()
            .filter_map(|t: &String| t.split('_').next())
            .collect();
        jobs.sort_unstable();
        jobs.dedup();
        let states = task_states(&jobs);
        let failures = last_failed
            .into_iter()
            .filter_map(|(c, f)| f.map(|f| (c, f)))
            .collect();
        Self {
            tasks,
            states,
            failures,
        }
    }

    /// The cell's latest array task.
    fn task(&self, cell: &str) -> Option<&str> {
        self.tasks.get(cell).map(String::as_str)
    }

    /// Slurm's state of the cell's latest array task.
    fn state(&self, cell: &str) -> Option<&str> {
        self.task(cell)
            .and_then(|t| self.states.get(t))
            .map(String::as_str)
    }
}

/// The states Slurm reports for array tasks, `"<job>_<index>"` → state (`PENDING`,
/// `RUNNING`, ...), from `squeue` (queued and running tasks) and, where accounting is on,
/// `sacct` (ended ones); empty where neither runs.
pub(crate) fn task_states(jobs: &[&str]) -> HashMap<String, String> {
    let mut states = HashMap::new();
    if jobs.is_empty() {
        return states;
    }
    let run = |cmd: &mut Command| -> Option<String> {
        let out = cmd.output().ok()?;
        out.status
            .success()
            .then(|| String::from_utf8_lossy(&out.stdout).into_owned())
    };
    let list = jobs.join(",");
    let sacct =
        run(Command::new("sacct").args(["-n", "-P", "-X", "-j", &list, "-o", "JobID,State"]));
    let squeue = run(Command::new("squeue").args(["-h", "-r", "-o", "%i %T"]));
    // squeue last: a task it lists is queued or running now, whatever sacct kept
    for (text, sep) in [(sacct, '|'), (squeue, ' ')] {
        for line in text.iter().flat_map(|t| t.lines()) {
            if let Some((id, state)) = line.trim().split_once(sep) {
                let state = state.split_whitespace().next().unwrap_or("");
                states.insert(id.to_string(), state.to_string());
            }
        }
    }
    states
}

/// A cell's array task is queued or running.
fn active(state: &str) -> bool {
    matches!(
        state,
        "PENDING"
            | "RUNNING"
            | "CONFIGURING"
            | "COMPLETING"
            | "REQUEUED"
            | "RESIZING"
            | "SUSPENDED"
    )
}

/// `d3d sweep --runner slurm`: writes the job-array script for the cells that are neither done
/// nor queued or running, submits it (`sbatch --parsable`) and records the job in
/// `sweep.jsonl`; with `dry_run` prints the script and submits nothing.
pub(crate) fn submit(
    sw: &Sweep,
    cells: &[Cell],
    opts: &SlurmOptions,
    config: &Path,
    dry_run: bool,
) -> Result<()> {
    let sbatch = if dry_run { None } else { Some(need("sbatch")?) };
    let subs = Submissions::read(sw);
    let mut todo: Vec<&str> = Vec::new();
    for c in cells {
        if matches!(status(sw, c), Status::Done) {
            continue;
        }
        match subs.state(&c.name).filter(|s| active(s)) {
            Some(state) => println!("skip {} ({} in Slurm)", c.name, state.to_lowercase()),
            None => todo.push(&c.name),
        }
    }
    if todo.is_empty() {
        println!("nothing to submit: every cell is done, queued or running");
        return Ok(());
    }
    let exe = crate::runner::self_exe_path()?;
    let cwd = std::env::current_dir().context("the current directory")?;
    let text = script(sw, &todo, opts, &exe, &absolute(config)?, &cwd)?;
    let Some(sbatch) = sbatch else {
        print!("{text}");
        return Ok(());
    };
    let logs = sw.out.join("slurm");
    std::fs::create_dir_all(&logs).with_context(|| format!("cannot create {}", logs.display()))?;
    let ms = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_millis());
    let path = logs.join(format!("submit-{ms}.sh"));
    crate::write_atomic(&path, text.as_bytes())?;
    let out = Command::new(&sbatch)
        .arg("--parsable")
        .arg(&path)
        .output()
        .with_context(|| format!("cannot run {}", sbatch.display()))?;
    if !out.status.success() {
        let err = String::from_utf8_lossy(&out.stderr);
        let line = err
            .lines()
            .rev()
            .find(|l| !l.trim().is_empty())
            .unwrap_or("");
        bail!(
            "--runner slurm: sbatch refused {} ({}): {}",
            path.display(),
            crate::runner::exit_text(out.status),
            line.trim()
        );
    }
    // `--parsable`: "<job id>" or "<job id>;<cluster>"
    let stdout = String::from_utf8_lossy(&out.stdout);
    let job = stdout.trim().split(';').next().unwrap_or("").to_string();
    if job.is_empty() || !job.chars().all(|c| c.is_ascii_digit()) {
        bail!("--runner slurm: sbatch printed no job id ({stdout:?})");
    }
    let mut log = EventLog::open(&sw.out.join("sweep.jsonl"))?;
    log.log(
        None,
        Event::Submit {
            job: job.clone(),
            script: path.display().to_string(),
            cells: todo.iter().map(|c| c.to_string()).collect(),
        },
    )?;
    println!(
        "submitted job {job}: {} array tasks ({}); `d3d sweep --config {} --status` follows them",
        todo.len(),
        path.display(),
        sw.file
    );
    Ok(())
}

/// `d3d sweep --status`: each cell as done, running, pending, failed, partial or to do, from
/// the results on disk, `sweep.jsonl` and, for submitted cells, Slurm.
pub(crate) fn print_status(sw: &Sweep, cells: &[Cell]) {
    let subs = Submissions::read(sw);
    let mut counts: Vec<(&'static str, usize)> = Vec::new();
    println!("{:<10} {:<16} cell", "status", "slurm task");
    for c in cells {
        let word = match (status(sw, c), subs.state(&c.name)) {
            (Status::Done, _) => "done",
            (_, Some("RUNNING" | "COMPLETING" | "CONFIGURING")) => "running",
            (_, Some(s)) if active(s) => "pending",
            _ if subs.failures.contains_key(&c.name) => "failed",
            (Status::Partial { .. }, _) => "partial",
            (Status::Todo, _) => "to do",
        };
        match counts.iter_mut().find(|(w, _)| *w == word) {
            Some((_, n)) => *n += 1,
            None => counts.push((word, 1)),
        }
        let detail = match (word, subs.failures.get(&c.name), c.missing_dataset(sw)) {
            ("failed", Some(e), _) => format!("  ({e})"),
            ("done", _, _) => String::new(),
            (_, _, Some(d)) => format!("  (no data: {})", d.path.display()),
            _ => String::new(),
        };
        println!(
            "{word:<10} {:<16} {}{detail}",
            subs.task(&c.name).unwrap_or("-"),
            c.name
        );
    }
    let summary: Vec<String> = counts.iter().map(|(w, n)| format!("{n} {w}")).collect();
    println!("{} cells: {}", cells.len(), summary.join(", "));
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn flags_override_the_file_and_make_sbatch_lines() {
        let file = SlurmOptions {
            partition: Some("gpu".into()),
            time: Some("02:00:00".into()),
            mem: Some("8G".into()),
            extra: Some("--qos=low  --exclude=n1".into()),
            ..Default::default()
        };
        let flags = SlurmOptions {
            partition: Some("cpu".into()),
            cpus_per_task: Some(2),
            ..Default::default()
        };
        let o = file.overridden_by(&flags);
        assert_eq!(
            o.directives(),
            [
                "--cpus-per-task=2",
                "--partition=cpu",
                "--time=02:00:00",
                "--mem=8G",
                "--qos=low",
                "--exclude=n1"
            ]
        );
        assert_eq!(quote("it's"), r"'it'\''s'");
        assert!(active("PENDING") && active("RUNNING") && !active("COMPLETED"));
    }
}
