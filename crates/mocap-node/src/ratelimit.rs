//! Log policy for warnings we do not write ourselves: at most one line per cause per window.
//!
//! Our own code limits its warnings at the source, per reason and per port (see the bridge's port
//! task). Libraries do not: one hostile query on a zenoh-ext cache makes it warn once per cached
//! sample (measured: 7200 lines for one query, when the bridge used zenoh-ext's cache; other
//! nodes a user builds may). This formatter wraps the usual one and, for WARN and
//! ERROR events whose target is not one of ours, lets one event per callsite through per window,
//! counts the rest and appends the count to the next line that gets through.

use std::collections::HashMap;
use std::sync::Mutex;
use std::time::{Duration, Instant};

use tracing::callsite::Identifier;
use tracing::{Event, Level, Subscriber};
use tracing_subscriber::fmt::format::Writer;
use tracing_subscriber::fmt::{FmtContext, FormatEvent, FormatFields};
use tracing_subscriber::registry::LookupSpan;

/// Targets whose events are never limited here: our own crates, which limit at the source.
const OWN_TARGETS: [&str; 2] = ["mocap_", "sou_"];

/// A [`FormatEvent`] that rate-limits foreign warnings per callsite.
pub struct RateLimited<F> {
    inner: F,
    window: Duration,
    seen: Mutex<HashMap<Identifier, (Instant, u64)>>,
}

impl<F> RateLimited<F> {
    pub fn new(inner: F, window: Duration) -> Self {
        RateLimited { inner, window, seen: Mutex::new(HashMap::new()) }
    }

    /// `None`: suppress this event; `Some(n)`: write it, `n` similar ones were suppressed before it.
    fn admit(&self, event: &Event<'_>) -> Option<u64> {
        let meta = event.metadata();
        if *meta.level() > Level::WARN || OWN_TARGETS.iter().any(|t| meta.target().starts_with(t)) {
            return Some(0);
        }
        let now = Instant::now();
        let mut seen = self.seen.lock().unwrap_or_else(|p| p.into_inner());
        let entry = seen.entry(meta.callsite()).or_insert((now - self.window - Duration::from_millis(1), 0));
        if now.duration_since(entry.0) < self.window {
            entry.1 += 1;
            return None;
        }
        entry.0 = now;
        Some(std::mem::take(&mut entry.1))
    }
}

impl<S, N, F> FormatEvent<S, N> for RateLimited<F>
where
    S: Subscriber + for<'a> LookupSpan<'a>,
    N: for<'a> FormatFields<'a> + 'static,
    F: FormatEvent<S, N>,
{
    fn format_event(&self, ctx: &FmtContext<'_, S, N>, mut writer: Writer<'_>, event: &Event<'_>) -> std::fmt::Result {
        match self.admit(event) {
            None => Ok(()),
            Some(0) => self.inner.format_event(ctx, writer, event),
            Some(n) => {
                let mut line = String::new();
                self.inner.format_event(ctx, Writer::new(&mut line), event)?;
                let body = line.strip_suffix('\n').unwrap_or(&line);
                writeln!(writer, "{body} (+{n} more like this in the last {:?}, not shown)", self.window)
            }
        }
    }
}

/// At most one event per window, for our own warnings that a peer can trigger at any rate: `admit`
/// says whether to log now and how many were suppressed since the last one logged.
///
/// ```
/// # use std::time::Duration;
/// let every = mocap_node::ratelimit::Every::new(Duration::from_secs(5));
/// if let Some(suppressed) = every.admit() {
///     eprintln!("malformed reply (+{suppressed} more since the last warning)");
/// }
/// ```
#[derive(Debug)]
pub struct Every {
    window: Duration,
    state: Mutex<(Option<Instant>, u64)>,
}

impl Every {
    pub fn new(window: Duration) -> Every {
        Every { window, state: Mutex::new((None, 0)) }
    }

    /// `Some(n)`: log this one, `n` were suppressed before it; `None`: suppress it.
    pub fn admit(&self) -> Option<u64> {
        let now = Instant::now();
        let mut g = self.state.lock().unwrap_or_else(|p| p.into_inner());
        match g.0 {
            Some(t) if now.duration_since(t) < self.window => {
                g.1 += 1;
                None
            }
            _ => {
                g.0 = Some(now);
                Some(std::mem::take(&mut g.1))
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::{Arc, Mutex as StdMutex};
    use tracing_subscriber::fmt::MakeWriter;

    #[derive(Clone, Default)]
    struct Buf(Arc<StdMutex<Vec<u8>>>);

    impl std::io::Write for Buf {
        fn write(&mut self, b: &[u8]) -> std::io::Result<usize> {
            self.0.lock().unwrap().extend_from_slice(b);
            Ok(b.len())
        }
        fn flush(&mut self) -> std::io::Result<()> {
            Ok(())
        }
    }

    impl<'a> MakeWriter<'a> for Buf {
        type Writer = Buf;
        fn make_writer(&'a self) -> Buf {
            self.clone()
        }
    }

    fn lines(buf: &Buf) -> Vec<String> {
        String::from_utf8(buf.0.lock().unwrap().clone()).unwrap().lines().map(str::to_string).collect()
    }

    #[test]
    fn every_admits_one_per_window_and_counts_the_rest() {
        let e = Every::new(Duration::from_millis(200));
        assert_eq!(e.admit(), Some(0));
        assert_eq!((0..9).filter_map(|_| e.admit()).count(), 0);
        std::thread::sleep(Duration::from_millis(250));
        assert_eq!(e.admit(), Some(9));
        assert_eq!(e.admit(), None);
    }

    #[test]
    fn a_flood_of_foreign_warnings_becomes_one_line_then_a_count() {
        let buf = Buf::default();
        let window = Duration::from_millis(300);
        let fmt = RateLimited::new(tracing_subscriber::fmt::format(), window);
        let sub = tracing_subscriber::fmt().event_format(fmt).with_writer(buf.clone()).finish();
        tracing::subscriber::with_default(sub, || {
            let flood = || {
                for i in 0..1000 {
                    tracing::warn!(target: "zenoh_ext::advanced_cache", "Error replying to query {i}");
                }
            };
            flood();
            // Another cause is not affected by the first one's limit.
            tracing::warn!(target: "zenoh_ext::advanced_cache", "another cause");
            // Our own warnings are never limited here.
            for i in 0..3 {
                tracing::warn!(target: "sou_bridge::port", "ours {i}");
            }
            tracing::info!(target: "zenoh", "info is not limited");
            tracing::info!(target: "zenoh", "info is not limited");
            std::thread::sleep(window + Duration::from_millis(50));
            flood();
        });
        let l = lines(&buf);
        let replying: Vec<&String> = l.iter().filter(|x| x.contains("Error replying")).collect();
        assert_eq!(replying.len(), 2, "{l:#?}");
        assert!(replying[0].contains("query 0") && !replying[0].contains("more like this"), "{}", replying[0]);
        assert!(replying[1].contains("query 0") && replying[1].contains("(+999 more like this"), "{}", replying[1]);
        assert_eq!(l.iter().filter(|x| x.contains("another cause")).count(), 1);
        assert_eq!(l.iter().filter(|x| x.contains("ours")).count(), 3);
        assert_eq!(l.iter().filter(|x| x.contains("info is not limited")).count(), 2);
    }
}
