//! One progress display for the long calls (`evaluate`, `collect`, `train`): an indicatif bar (hidden
//! where stderr is not a terminal, or when the caller asks for none), and Python's signals
//! checked at every step, so Ctrl-C stops the call; the KeyboardInterrupt is kept and raised
//! once the library returns.

use std::ops::ControlFlow;

use d3d_algos::collect::CollectProgress;
use d3d_algos::EvalProgress;
use pyo3::prelude::*;

pub(crate) struct Bar {
    bar: Option<indicatif::ProgressBar>,
    interrupt: Option<PyErr>,
}

impl Bar {
    /// A bar over `total` units named by `unit` (`env steps`, `transitions`); none unless
    /// `show`.
    pub(crate) fn new(show: bool, total: usize, unit: &str) -> Self {
        let bar = show.then(|| {
            let b = indicatif::ProgressBar::new(total as u64);
            let template = format!(
                "{{spinner}} {{msg}} [{{bar:30}}] {{human_pos}}/{{human_len}} {unit}, {{per_sec}}, ETA {{eta}}"
            );
            if let Ok(style) = indicatif::ProgressStyle::with_template(&template) {
                b.set_style(style.progress_chars("=> "));
            }
            b
        });
        Self {
            bar,
            interrupt: None,
        }
    }

    fn message(&self, what: &str) {
        if let Some(b) = &self.bar {
            b.set_message(what.to_string());
        }
    }

    fn inc(&self, n: usize) {
        if let Some(b) = &self.bar {
            b.inc(n as u64);
        }
    }

    fn check(&mut self) -> Option<String> {
        let e = Python::attach(|py| py.check_signals()).err()?;
        self.interrupt = Some(e);
        Some("interrupted".into())
    }

    /// The library's result, or the interrupt that stopped it; `error` maps its error.
    pub(crate) fn finish<T, E>(
        self,
        result: Result<T, E>,
        error: impl Fn(E) -> PyErr,
    ) -> PyResult<T> {
        if let Some(b) = &self.bar {
            b.finish_and_clear();
        }
        match (self.interrupt, result) {
            (Some(e), _) => Err(e),
            (None, r) => r.map_err(error),
        }
    }
}

impl EvalProgress for Bar {
    fn setting(&mut self, what: &str) {
        self.message(what);
    }
    fn steps(&mut self, n: usize) {
        self.inc(n);
    }
    fn stop(&mut self) -> Option<String> {
        self.check()
    }
}

impl CollectProgress for Bar {
    fn part(&mut self, what: &str) {
        self.message(&format!("collect {what}"));
    }
    fn transitions(&mut self, n: usize) {
        self.inc(n);
    }
    fn stop(&mut self) -> Option<String> {
        self.check()
    }
}

impl Bar {
    /// A training step's progress: the bar follows it, and Python's signals (Ctrl-C) stop the
    /// run, which then saves a checkpoint of the step it is at.
    pub(crate) fn train_step(&mut self, p: &d3d_algos::TrainProgress) -> ControlFlow<()> {
        if let Some(b) = &self.bar {
            b.set_length(p.total as u64);
            b.set_position(p.step as u64);
            if let Some(m) = &p.message {
                b.set_message(m.clone());
            }
        }
        self.flow()
    }

    /// An online run's environment step: the bar follows it (with the latest evaluation), and
    /// Python's signals (Ctrl-C) stop the run at its last checkpoint.
    pub(crate) fn online_step(&mut self, p: &d3d_algos::online::OnlineProgress) -> ControlFlow<()> {
        if let Some(b) = &self.bar {
            b.set_length(p.total as u64);
            b.set_position(p.step as u64);
            if p.step.is_multiple_of(1000) {
                let eval = p.last_eval.map_or("-".into(), |r| format!("{r:.0}"));
                b.set_message(format!("eval {eval}"));
            }
        }
        self.flow()
    }

    /// Break once Python's signals say so.
    fn flow(&mut self) -> ControlFlow<()> {
        match self.check() {
            Some(_) => ControlFlow::Break(()),
            None => ControlFlow::Continue(()),
        }
    }

    /// A warning, printed above the bar.
    pub(crate) fn warn(&self, what: &str) {
        match &self.bar {
            Some(b) => b.suspend(|| eprintln!("warning: {what}")),
            None => eprintln!("warning: {what}"),
        }
    }
}
