//! Running the cells: the [`CellRunner`] seam, and [`LocalRunner`], which runs each cell's
//! training and evaluation as child processes of the `d3d` binary, `jobs` at once, while memory
//! allows.

use std::collections::VecDeque;
use std::ffi::OsString;
use std::fmt::Display;
use std::fs::OpenOptions;
use std::io::Write as _;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use d3d_algos::Algo;
use d3d_core::stop::{signal_name, StopSignal};
use indicatif::{ProgressBar, ProgressStyle};

use crate::cells::*;
use crate::estimate::*;
use crate::events::*;
use crate::spec::*;

/// A cell with a child process running.
pub(crate) struct Running {
    pub(crate) cell: usize,
    pub(crate) phase: Phase,
    pub(crate) child: Child,
    pub(crate) started: Instant,
    pub(crate) mem: u64,
}

pub struct Failure {
    pub(crate) cell: String,
    pub(crate) phase: Phase,
    pub(crate) error: String,
    pub(crate) log: PathBuf,
}

/// Children die with the sweep: `PR_SET_PDEATHSIG` = SIGKILL (delivered when the thread
/// that spawned them, the sweep's main thread, ends).
#[cfg(target_os = "linux")]
pub(crate) fn die_with_parent(cmd: &mut Command) {
    use std::os::unix::process::CommandExt;
    let parent = std::process::id() as libc::pid_t;
    // SAFETY: the closure runs in the forked child before exec and only makes
    // async-signal-safe calls (prctl, getppid, _exit).
    unsafe {
        cmd.pre_exec(move || {
            if libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGKILL as libc::c_ulong) != 0 {
                return Err(std::io::Error::last_os_error());
            }
            // the sweep died between fork and prctl: no signal will come
            if libc::getppid() != parent {
                libc::_exit(1);
            }
            Ok(())
        });
    }
}

#[cfg(not(target_os = "linux"))]
pub(crate) fn die_with_parent(_cmd: &mut Command) {}

/// A cell's child process, `exe args`, on one core: `--threads 1` (in `args`) for libtorch and
/// `RAYON_NUM_THREADS=1` for the env stepping, so `jobs` cells use `jobs` cores. With the
/// default two rayon threads a cell's envs wait for a descheduled thread at every step: a D3D
/// evaluation (`cpu` model, 4 episodes at μ = 0.4) beside two busy jobs took 74 s, 51 s on one.
pub(crate) fn child_command(exe: &Path, args: &[OsString]) -> Command {
    let mut cmd = Command::new(exe);
    cmd.args(args).env("RAYON_NUM_THREADS", "1");
    cmd
}

/// Starts `exe args` with stdout and stderr appended to `log` (after a `# ...` header line).
/// The temp files a killed phase left in the log's (the cell's) folder are removed first: the
/// sweep holds its `out`, and no phase of the cell runs yet.
pub(crate) fn spawn(exe: &Path, args: &[OsString], log: &Path) -> Result<Child> {
    if let Some(dir) = log.parent() {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
        d3d_core::fsx::remove_stale_temps(dir)
            .with_context(|| format!("cannot clean {}", dir.display()))?;
    }
    let mut out = OpenOptions::new()
        .create(true)
        .append(true)
        .open(log)
        .with_context(|| format!("cannot open {}", log.display()))?;
    let line: Vec<String> = args
        .iter()
        .map(|a| a.to_string_lossy().into_owned())
        .collect();
    writeln!(out, "# d3d {}", line.join(" "))
        .with_context(|| format!("cannot write {}", log.display()))?;
    let err = out.try_clone()?;
    let mut cmd = child_command(exe, args);
    cmd.stdin(Stdio::null()).stdout(out).stderr(err);
    die_with_parent(&mut cmd);
    cmd.spawn()
        .with_context(|| format!("cannot start {}", exe.display()))
}

/// Asks `child` to stop (SIGTERM); one that has exited already is left alone.
fn terminate(child: &Child) {
    #[cfg(unix)]
    if let Ok(pid) = libc::pid_t::try_from(child.id()) {
        // SAFETY: kill(2) with a valid signal; the child is not reaped yet, so its pid is ours
        unsafe {
            libc::kill(pid, libc::SIGTERM);
        }
    }
    #[cfg(not(unix))]
    let _ = child;
}

pub(crate) fn csv<T: Display>(xs: &[T]) -> String {
    xs.iter()
        .map(|x| x.to_string())
        .collect::<Vec<_>>()
        .join(",")
}

pub(crate) fn train_args(sw: &Sweep, cell: &Cell, resume: bool) -> Vec<OsString> {
    let a = &sw.algos[cell.algo];
    let task = &sw.tasks[cell.task];
    if a.algo.trained_online() {
        // RLRD: `d3d train-online rlrd` under the cell's drop rate (its delay cap the
        // paper's, 7 when μ > 0)
        let mut v: Vec<OsString> = vec!["train-online".into(), a.algo.tag().into()];
        v.extend(["--env".into(), task.env.clone().into()]);
        if let Some(p) = a.preset {
            v.extend(["--preset".into(), p.name().into()]);
        }
        // always the sweep's length, so a resumed run trains to it
        let steps = crate::estimate::target_steps(sw, cell);
        v.extend(["--steps".into(), steps.to_string().into()]);
        v.extend(["--seed".into(), cell.seed.unwrap_or(0).to_string().into()]);
        v.extend([
            "--drop-rate".into(),
            cell.train_drop.unwrap_or(0.0).to_string().into(),
        ]);
        v.extend(["--out".into(), cell.run_dir().into_os_string()]);
        v.extend(["--threads".into(), "1".into()]);
        if resume {
            v.push("--resume".into());
        }
        return v;
    }
    let mut v: Vec<OsString> = vec!["train".into(), "--algo".into(), a.algo.tag().into()];
    v.extend(["--env".into(), task.env.clone().into()]);
    if let Some(d) = cell.dataset {
        v.extend([
            "--dataset".into(),
            task.datasets[d].path.clone().into_os_string(),
        ]);
    }
    // a resumed run keeps its own config.toml (`d3d train` refuses --config with --resume)
    match (a.config_for(&task.env), resume) {
        (Some(path), false) => v.extend(["--config".into(), path.as_os_str().to_owned()]),
        (Some(_), true) => {}
        (None, _) => {
            if let Some(p) = a.preset {
                v.extend(["--preset".into(), p.name().into()]);
            }
        }
    }
    if let Some(s) = a.steps {
        v.extend(["--steps".into(), s.to_string().into()]);
    }
    if let Some(s) = cell.seed {
        v.extend(["--seed".into(), s.to_string().into()]);
    }
    if let Some(rate) = cell.train_drop {
        // the mask's seed is the training seed: each seed sees its own pattern
        v.extend(["--train-drop-rate".into(), rate.to_string().into()]);
        v.extend([
            "--train-drop-seed".into(),
            cell.seed.unwrap_or(0).to_string().into(),
        ]);
    }
    v.extend(["--out".into(), cell.run_dir().into_os_string()]);
    v.extend(["--threads".into(), "1".into()]);
    if resume {
        v.push("--resume".into());
    }
    v
}

pub(crate) fn eval_args(sw: &Sweep, cell: &Cell) -> Vec<OsString> {
    let a = &sw.algos[cell.algo];
    let task = &sw.tasks[cell.task];
    let mut v: Vec<OsString> = vec!["eval".into()];
    match &a.policy {
        Some(p) => v.extend([
            "--env".into(),
            task.env.clone().into(),
            "--policy".into(),
            p.clone().into(),
        ]),
        None => v.extend(["--run".into(), cell.run_dir().into_os_string()]),
    }
    v.extend(["--drop-rates".into(), csv(&cell.drop_rates(sw)).into()]);
    v.extend(["--episodes".into(), sw.episodes.to_string().into()]);
    v.extend(["--seed".into(), sw.eval_seed.to_string().into()]);
    v.extend(["--label".into(), a.label.clone().into()]);
    if let Some(d) = cell.dataset {
        v.extend(["--dataset".into(), task.datasets[d].name.clone().into()]);
    }
    if a.algo == Algo::D3d {
        let e: Vec<&str> = a.estimation.iter().map(|e| e.name()).collect();
        v.extend(["--estimation".into(), e.join(",").into()]);
    }
    v.extend(["--json".into(), cell.results().into_os_string()]);
    v.extend(["--threads".into(), "1".into()]);
    v
}

/// The error line of a child's log: its last attempt's last `d3d: ...` line, else its last
/// non-empty line.
pub(crate) fn last_error_line(log: &Path) -> String {
    let text = std::fs::read_to_string(log).unwrap_or_default();
    let attempt = text.rsplit("\n# d3d ").next().unwrap_or(&text);
    let lines: Vec<&str> = attempt
        .lines()
        .skip(1)
        .map(str::trim)
        .filter(|l| !l.is_empty())
        .collect();
    lines
        .iter()
        .rev()
        .find(|l| l.starts_with("d3d:"))
        .or(lines.last())
        .map_or_else(|| "(no output)".to_string(), |l| l.to_string())
}

pub(crate) fn exit_text(st: ExitStatus) -> String {
    #[cfg(unix)]
    {
        use std::os::unix::process::ExitStatusExt;
        if let Some(sig) = st.signal() {
            return format!("killed by signal {sig}");
        }
    }
    match st.code() {
        Some(c) => format!("exit {c}"),
        None => "exit ?".into(),
    }
}

/// How a sweep's cells get run: each cell is its training (for a trained algorithm, with
/// resume) and then its evaluation into `results.json`, the same folders whichever runner runs
/// them, so a grid may be started by one runner and finished by another.
pub trait CellRunner {
    /// Cells it runs at once.
    fn slots(&self) -> usize;
    /// Runs the cells `todo` (indices into `cells`, in order), logging each start, end and
    /// failure to `log`; returns the failures.
    fn run(
        &mut self,
        sw: &Sweep,
        cells: &[Cell],
        todo: &[usize],
        log: &mut EventLog,
    ) -> Result<Vec<Failure>>;
}

/// Runs each cell's phases as child processes of the `d3d` binary `exe` (one core each:
/// `--threads 1`, `RAYON_NUM_THREADS=1`), `jobs` cells at once, a cell starting only when its
/// memory estimate fits in what the machine has available beside the running ones.
/// Once `stop` is set, it starts nothing more and asks its running children to stop (SIGTERM:
/// a training saves a checkpoint where it is and exits).
pub struct LocalRunner {
    pub exe: PathBuf,
    pub jobs: usize,
    pub stop: StopSignal,
}

impl LocalRunner {
    /// This very binary, `jobs` at once.
    pub fn new(jobs: usize, stop: StopSignal) -> Result<Self> {
        Ok(Self {
            exe: self_exe()?,
            jobs,
            stop,
        })
    }
}

impl CellRunner for LocalRunner {
    fn slots(&self) -> usize {
        self.jobs
    }

    fn run(
        &mut self,
        sw: &Sweep,
        cells: &[Cell],
        todo: &[usize],
        log: &mut EventLog,
    ) -> Result<Vec<Failure>> {
        run_local(&self.exe, self.jobs, &self.stop, sw, cells, todo, log)
    }
}

/// [`LocalRunner`]'s scheduling loop: reap finished children (a train phase is followed by its
/// eval), then start cells while slots and memory allow; once `stop` is set, only reap.
fn run_local(
    exe: &Path,
    jobs: usize,
    stop: &StopSignal,
    sw: &Sweep,
    cells: &[Cell],
    todo: &[usize],
    log: &mut EventLog,
) -> Result<Vec<Failure>> {
    let mut pending: VecDeque<usize> = todo.iter().copied().collect();
    let bar = ProgressBar::new(pending.len() as u64);
    bar.set_style(
        ProgressStyle::with_template(
            "{spinner} [{elapsed_precise}] [{bar:30}] {pos}/{len} cells, ETA {eta} {wide_msg}",
        )?
        .progress_chars("=> "),
    );
    bar.enable_steady_tick(Duration::from_millis(250));
    let mut running: Vec<Running> = Vec::new();
    let mut failures: Vec<Failure> = Vec::new();
    let mut waiting_for: Option<usize> = None;
    let mut stopping = false;
    loop {
        if let (false, Some(sig)) = (stopping, stop.requested()) {
            stopping = true;
            pending.clear();
            // SIGTERM, not the signal itself: a second SIGINT makes a child exit at once,
            // and a Ctrl-C at a terminal has sent them the first already
            for r in &running {
                terminate(&r.child);
            }
            bar.suspend(|| {
                println!(
                    "{}: stopping {} at {} (a second Ctrl-C exits at once)",
                    signal_name(sig),
                    count(running.len(), "running cell"),
                    if running.len() == 1 {
                        "its checkpoint"
                    } else {
                        "their checkpoints"
                    }
                )
            });
        }
        // reap the children that ended
        let mut i = 0;
        while i < running.len() {
            let Some(exit) = running[i].child.try_wait().context("waiting for a child")? else {
                i += 1;
                continue;
            };
            let r = running.swap_remove(i);
            let cell = &cells[r.cell];
            let log_path = cell.dir.join(format!("{}.log", r.phase));
            let secs = r.started.elapsed().as_secs_f64();
            let failed = |error: String, log: &mut EventLog, failures: &mut Vec<Failure>| {
                bar.suspend(|| println!("failed {} ({}): {error}", cell.name, r.phase));
                bar.inc(1);
                failures.push(Failure {
                    cell: cell.name.clone(),
                    phase: r.phase,
                    error: error.clone(),
                    log: log_path.clone(),
                });
                log.log(
                    Some(&cell.name),
                    Event::Failed {
                        phase: r.phase,
                        seconds: secs,
                        error,
                        log: Some(log_path.display().to_string()),
                    },
                )
            };
            if stopping && !(exit.success() && r.phase == Phase::Eval) {
                let line = last_error_line(&log_path);
                let why = if line.starts_with("d3d:") {
                    line
                } else {
                    exit_text(exit)
                };
                bar.suspend(|| println!("stopped {} ({}): {why}", cell.name, r.phase));
                log.log(
                    Some(&cell.name),
                    Event::Stopped {
                        phase: r.phase,
                        seconds: secs,
                    },
                )?;
                continue;
            }
            if !exit.success() {
                let error = format!("{}: {}", exit_text(exit), last_error_line(&log_path));
                failed(error, log, &mut failures)?;
                continue;
            }
            match r.phase {
                Phase::Train => {
                    let args = eval_args(sw, cell);
                    match spawn(exe, &args, &cell.dir.join("eval.log")) {
                        Ok(child) => {
                            log.log(
                                Some(&cell.name),
                                Event::Start {
                                    phase: Phase::Eval,
                                    pid: Some(child.id()),
                                    resume: false,
                                    from_step: None,
                                    mem_estimate: None,
                                },
                            )?;
                            running.push(Running {
                                phase: Phase::Eval,
                                child,
                                ..r
                            });
                        }
                        Err(e) => failed(format!("{e:#}"), log, &mut failures)?,
                    }
                }
                Phase::Eval => {
                    let ok = read_results(&cell.results()).is_some_and(|f| covers(&f, sw, cell));
                    if ok {
                        bar.suspend(|| println!("done {} in {}", cell.name, human_secs(secs)));
                        bar.inc(1);
                        log.log(Some(&cell.name), Event::Done { seconds: secs })?;
                    } else {
                        let error = format!(
                            "{} does not hold the sweep's settings",
                            cell.results().display()
                        );
                        failed(error, log, &mut failures)?;
                    }
                }
            }
        }
        // start cells while slots and memory allow
        while running.len() < jobs {
            let Some(&next) = pending.front() else { break };
            let cell = &cells[next];
            let need = mem_estimate(sw, cell);
            let avail = mem_available();
            let reserved: u64 = running
                .iter()
                .map(|r| r.mem.saturating_sub(rss(r.child.id()).unwrap_or(0)))
                .sum();
            let fits = avail.is_none_or(|a| need + reserved <= a);
            if !fits && !running.is_empty() {
                if waiting_for != Some(next) {
                    waiting_for = Some(next);
                    log.log(
                        Some(&cell.name),
                        Event::WaitMemory {
                            need,
                            reserved,
                            available: avail,
                        },
                    )?;
                }
                bar.set_message(format!(
                    "{} waits for memory ({} needed, {} available)",
                    cell.name,
                    mib(need),
                    mib(avail.unwrap_or(0).saturating_sub(reserved))
                ));
                break;
            }
            if !fits {
                bar.suspend(|| {
                    println!(
                        "warning: {} may not fit in memory ({} estimated, {} available); \
                         starting it as nothing else runs",
                        cell.name,
                        mib(need),
                        mib(avail.unwrap_or(0))
                    )
                });
            }
            pending.pop_front();
            let (phase, args, resume) = if cell.trains(sw) {
                let resume = cell.run_dir().join("config.toml").is_file();
                (Phase::Train, train_args(sw, cell, resume), resume)
            } else {
                (Phase::Eval, eval_args(sw, cell), false)
            };
            // the step a resumed run goes on from (for `Calibration`)
            let from_step = resume.then(|| checkpoint_step(&cell.run_dir()).unwrap_or(0));
            let started = Instant::now();
            match spawn(exe, &args, &cell.dir.join(format!("{phase}.log"))) {
                Ok(child) => {
                    log.log(
                        Some(&cell.name),
                        Event::Start {
                            phase,
                            pid: Some(child.id()),
                            resume,
                            from_step,
                            mem_estimate: Some(need),
                        },
                    )?;
                    running.push(Running {
                        cell: next,
                        phase,
                        child,
                        started,
                        mem: need,
                    });
                }
                Err(e) => {
                    let error = format!("{e:#}");
                    bar.suspend(|| println!("failed {} ({phase}): {error}", cell.name));
                    bar.inc(1);
                    log.log(
                        Some(&cell.name),
                        Event::Failed {
                            phase,
                            seconds: 0.0,
                            error: error.clone(),
                            log: None,
                        },
                    )?;
                    failures.push(Failure {
                        cell: cell.name.clone(),
                        phase,
                        error,
                        log: cell.dir.join(format!("{phase}.log")),
                    });
                }
            }
        }
        if running.is_empty() && pending.is_empty() {
            break;
        }
        if waiting_for.is_none_or(|w| pending.front() != Some(&w)) {
            let names: Vec<String> = running
                .iter()
                .map(|r| format!("{} ({})", cells[r.cell].name, r.phase))
                .collect();
            bar.set_message(names.join(", "));
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    bar.finish_and_clear();
    Ok(failures)
}

// ---------------------------------------------------------------------------------------------
// Results: tables, figures, JSON

/// The executable children run: this very binary. On Linux `/proc/self/exe`, which a child
/// execs as the parent's own file even after a rebuild replaced (unlinked) it on disk, where
/// `current_exe` would name a path that is gone (`... (deleted)`) or a newer build.
/// The path of this binary as other processes (a Slurm node) run it: `current_exe`, which
/// must still be there.
pub(crate) fn self_exe_path() -> Result<PathBuf> {
    let p = std::env::current_exe().context("cannot find the d3d executable")?;
    anyhow::ensure!(
        p.is_file(),
        "{}: the d3d executable is gone (rebuilt while this ran?)",
        p.display()
    );
    Ok(p)
}

pub(crate) fn self_exe() -> Result<PathBuf> {
    let proc = Path::new("/proc/self/exe");
    if proc.exists() {
        return Ok(proc.to_path_buf());
    }
    std::env::current_exe().context("cannot find the d3d executable")
}
