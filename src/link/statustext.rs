//! The one rate limit of STATUSTEXT. Every text the daemon sends as
//! STATUSTEXT passes a [`StatusLimiter`] (the links' [`super::hub::Outbox`]
//! holds it), whoever sends it: operator reports, forwarded log warnings,
//! answers to bad requests, failed saves.
//!
//! - An identical text (same severity and destination) arriving within
//!   [`REPEAT_WINDOW_US`] of the previous one is not sent again: it is
//!   counted, and `(repeated N times)` follows once the streak ends (a
//!   different text, or [`REPEAT_WINDOW_US`] without a repeat) or, while it
//!   goes on, every [`SUMMARY_EVERY_US`].
//! - What is left is paced by a token bucket: [`BURST`] texts at once, then
//!   [`PER_SECOND`] per second; the last [`RESERVE`] of a full bucket are
//!   kept for errors and worse, so a flood of warnings cannot hide a lost
//!   camera. A text over the limit is dropped and counted
//!   ([`StatusLimiter::dropped`]); `N STATUSTEXT dropped (rate limit)` says
//!   how many went missing since the last such note, once
//!   [`DROP_QUIET_US`] pass without a drop or, during a flood, every
//!   [`DROP_NOTE_EVERY_US`] (the texts in between are a sample of the
//!   flood). A repeat summary over the limit is dropped the same way.
//!
//! The log is not limited: each sender logs its text before sending it
//! (the log file is bounded by rotation), so what a ground station misses
//! is in the log. A text counts once, however many 50-byte chunks it takes.

use core::fmt::Write;

use mavlink::dialects::common::MavSeverity;

use super::messages::STATUSTEXT_MAX;

/// Texts sent at once before the pacing starts (a start-up report of up to
/// eight configuration problems, the sensors and the camera fits).
pub const BURST: u64 = 12;
/// Texts per second after a burst.
pub const PER_SECOND: u64 = 2;
/// Texts of a full bucket only errors and worse may use.
pub const RESERVE: u64 = 2;
/// An identical text this soon after the previous one is a repeat (µs).
pub const REPEAT_WINDOW_US: u64 = 2_000_000;
/// A streak of repeats is summarised at least this often (µs).
pub const SUMMARY_EVERY_US: u64 = 10_000_000;
/// Dropped texts are told once none was dropped for this long (µs)…
pub const DROP_QUIET_US: u64 = 1_000_000;
/// …or, while drops go on, this often (µs).
pub const DROP_NOTE_EVERY_US: u64 = 5_000_000;

/// Credit one text costs (µs of refill).
const COST_US: u64 = 1_000_000 / PER_SECOND;

/// Where a text goes: one link, or every link (`None`).
pub type Dest = Option<usize>;

/// Receives what the limiter lets through.
pub type Emit<'a> = dyn FnMut(Dest, MavSeverity, &str) + 'a;

/// The last text let through, and its repeats since.
#[derive(Debug)]
struct Streak {
    dest: Dest,
    severity: MavSeverity,
    text: String,
    repeats: u64,
    last_seen_us: u64,
    summarised_us: u64,
}

/// Decides which STATUSTEXTs are sent; time is CLOCK_MONOTONIC µs.
#[derive(Debug)]
pub struct StatusLimiter {
    credit_us: u64,
    refilled_us: Option<u64>,
    streak: Streak,
    /// Whether `streak` holds a text.
    shown: bool,
    dropped_unreported: u64,
    dropped: u64,
    last_drop_us: u64,
    /// When dropped texts were last told.
    noted_us: Option<u64>,
}

impl Default for StatusLimiter {
    fn default() -> Self {
        Self {
            credit_us: BURST * COST_US,
            refilled_us: None,
            streak: Streak {
                dest: None,
                severity: MavSeverity::MAV_SEVERITY_INFO,
                // Texts are cut to this: no allocation once running.
                text: String::with_capacity(STATUSTEXT_MAX),
                repeats: 0,
                last_seen_us: 0,
                summarised_us: 0,
            },
            shown: false,
            dropped_unreported: 0,
            dropped: 0,
            last_drop_us: 0,
            noted_us: None,
        }
    }
}

impl StatusLimiter {
    /// Offers `text` for `dest` at `now_us`; `emit` gets what is sent now
    /// (a summary due first, then the text, if the limit allows).
    pub fn offer(
        &mut self,
        now_us: u64,
        dest: Dest,
        severity: MavSeverity,
        text: &str,
        emit: &mut Emit<'_>,
    ) {
        self.refill(now_us);
        let text = cut(text);
        if self.is_repeat(now_us, dest, severity, text) {
            self.streak.repeats += 1;
            self.streak.last_seen_us = now_us;
            return;
        }
        self.end_streak(now_us, emit);
        self.report_dropped(now_us, emit);
        self.shown = self.admit(severity);
        if self.shown {
            emit(dest, severity, text);
            self.start_streak(now_us, dest, severity, text);
        } else {
            self.drop_one(now_us);
        }
    }

    /// Sends what has come due by `now_us`: the summary of a streak of
    /// repeats that ended or goes on, the count of dropped texts. Call it
    /// often (the service loop does, every iteration).
    pub fn poll(&mut self, now_us: u64, emit: &mut Emit<'_>) {
        self.refill(now_us);
        let s = &self.streak;
        let ended = now_us.saturating_sub(s.last_seen_us) > REPEAT_WINDOW_US;
        let long = now_us.saturating_sub(s.summarised_us) >= SUMMARY_EVERY_US;
        if self.shown && s.repeats > 0 && (ended || long) && self.admit(s.severity) {
            self.summarise(emit);
            self.streak.summarised_us = now_us;
        }
        self.report_dropped(now_us, emit);
    }

    /// Texts dropped by the rate limit so far (repeats collapsed into a
    /// summary do not count).
    pub fn dropped(&self) -> u64 {
        self.dropped
    }

    fn is_repeat(&self, now_us: u64, dest: Dest, severity: MavSeverity, text: &str) -> bool {
        let s = &self.streak;
        self.shown
            && s.dest == dest
            && s.severity == severity
            && s.text == text
            && now_us.saturating_sub(s.last_seen_us) <= REPEAT_WINDOW_US
    }

    fn start_streak(&mut self, now_us: u64, dest: Dest, severity: MavSeverity, text: &str) {
        let s = &mut self.streak;
        s.dest = dest;
        s.severity = severity;
        s.text.clear();
        s.text.push_str(text);
        s.repeats = 0;
        s.last_seen_us = now_us;
        s.summarised_us = now_us;
    }

    /// A different text comes: the repeats of the last one are told now.
    fn end_streak(&mut self, now_us: u64, emit: &mut Emit<'_>) {
        if !self.shown || self.streak.repeats == 0 {
            return;
        }
        if self.admit(self.streak.severity) {
            self.summarise(emit);
        } else {
            self.drop_one(now_us);
        }
    }

    fn summarise(&mut self, emit: &mut Emit<'_>) {
        let n = self.streak.repeats;
        let mut note = heapless::String::<48>::new();
        // 48 bytes hold the longest count.
        let _ = write!(note, "(repeated {n} time{})", if n == 1 { "" } else { "s" });
        emit(self.streak.dest, self.streak.severity, &note);
        self.streak.repeats = 0;
    }

    fn report_dropped(&mut self, now_us: u64, emit: &mut Emit<'_>) {
        let quiet = now_us.saturating_sub(self.last_drop_us) >= DROP_QUIET_US;
        let noted_long_ago = self
            .noted_us
            .is_none_or(|t| now_us.saturating_sub(t) >= DROP_NOTE_EVERY_US);
        let due = self.dropped_unreported > 0 && (quiet || noted_long_ago);
        if !due || !self.admit(MavSeverity::MAV_SEVERITY_WARNING) {
            return;
        }
        let mut note = heapless::String::<48>::new();
        let _ = write!(
            note,
            "{} STATUSTEXT dropped (rate limit)",
            self.dropped_unreported
        );
        log::info!("{note}; they are in the log");
        emit(None, MavSeverity::MAV_SEVERITY_WARNING, &note);
        self.dropped_unreported = 0;
        self.noted_us = Some(now_us);
    }

    fn drop_one(&mut self, now_us: u64) {
        self.dropped += 1;
        self.dropped_unreported += 1;
        self.last_drop_us = now_us;
    }

    fn refill(&mut self, now_us: u64) {
        let since = self.refilled_us.map_or(0, |t| now_us.saturating_sub(t));
        self.credit_us = (self.credit_us + since).min(BURST * COST_US);
        self.refilled_us = Some(now_us);
    }

    /// Takes one text's credit if `severity` may have it.
    fn admit(&mut self, severity: MavSeverity) -> bool {
        // Discriminants: 0 emergency … 3 error … 7 debug.
        let error_or_worse = severity as u8 <= MavSeverity::MAV_SEVERITY_ERROR as u8;
        let keep = if error_or_worse { 0 } else { RESERVE * COST_US };
        let ok = self.credit_us >= COST_US + keep;
        if ok {
            self.credit_us -= COST_US;
        }
        ok
    }
}

/// `text` as far as a STATUSTEXT carries it.
fn cut(text: &str) -> &str {
    let mut end = text.len().min(STATUSTEXT_MAX);
    while !text.is_char_boundary(end) {
        end -= 1;
    }
    &text[..end]
}

#[cfg(test)]
mod tests {
    use super::*;
    use MavSeverity::*;

    /// What was let through: (time µs, destination, text).
    #[derive(Default)]
    struct Sent(Vec<(u64, Dest, String)>);

    fn offer(l: &mut StatusLimiter, sent: &mut Sent, t: u64, severity: MavSeverity, text: &str) {
        l.offer(t, None, severity, text, &mut |d, _, x| {
            sent.0.push((t, d, x.to_string()))
        });
    }

    fn poll(l: &mut StatusLimiter, sent: &mut Sent, t: u64) {
        l.poll(t, &mut |d, _, x| sent.0.push((t, d, x.to_string())));
    }

    fn texts(sent: &Sent) -> Vec<&str> {
        sent.0.iter().map(|(_, _, x)| x.as_str()).collect()
    }

    #[test]
    fn repeats_collapse_into_one_text_and_a_count() {
        let mut l = StatusLimiter::default();
        let mut sent = Sent::default();
        for i in 0..1000 {
            offer(
                &mut l,
                &mut sent,
                i * 1000,
                MAV_SEVERITY_WARNING,
                "sonar lost",
            );
        }
        poll(&mut l, &mut sent, 1_500_000);
        assert_eq!(texts(&sent), ["sonar lost"], "still repeating");
        poll(&mut l, &mut sent, 4_000_000);
        assert_eq!(texts(&sent), ["sonar lost", "(repeated 999 times)"]);
        offer(
            &mut l,
            &mut sent,
            5_000_000,
            MAV_SEVERITY_WARNING,
            "sonar lost",
        );
        assert_eq!(sent.0.len(), 3, "after the window it is news again");
        offer(
            &mut l,
            &mut sent,
            5_000_001,
            MAV_SEVERITY_WARNING,
            "sonar lost",
        );
        offer(
            &mut l,
            &mut sent,
            5_000_002,
            MAV_SEVERITY_WARNING,
            "sonar back",
        );
        assert_eq!(
            texts(&sent)[3..],
            ["(repeated 1 time)", "sonar back"],
            "a different text ends the streak"
        );
        assert_eq!(l.dropped(), 0);
    }

    #[test]
    fn an_endless_streak_is_summarised_periodically() {
        let mut l = StatusLimiter::default();
        let mut sent = Sent::default();
        for i in 0..250 {
            let t = i * 100_000;
            offer(&mut l, &mut sent, t, MAV_SEVERITY_WARNING, "rejected: x");
            poll(&mut l, &mut sent, t);
        }
        assert_eq!(
            texts(&sent),
            [
                "rejected: x",
                "(repeated 100 times)",
                "(repeated 100 times)"
            ]
        );
    }

    #[test]
    fn a_flood_is_paced_counted_and_reported() {
        let mut l = StatusLimiter::default();
        let mut sent = Sent::default();
        // 100 000 different texts within 4 s.
        for i in 0..100_000u64 {
            let t = i * 40;
            offer(
                &mut l,
                &mut sent,
                t,
                MAV_SEVERITY_WARNING,
                &format!("bad key {i}"),
            );
            poll(&mut l, &mut sent, t);
        }
        let n = sent.0.len() as u64;
        // The burst less the reserve, then 2 per second (texts and notes).
        assert!(n <= BURST - RESERVE + 4 * PER_SECOND + 1, "{n} sent");
        assert_eq!(l.dropped() + n, 100_000 + notes(&sent));
        let flood = texts(&sent)
            .iter()
            .filter(|t| t.starts_with("bad key"))
            .count();
        assert!(
            flood as u64 > BURST - RESERVE + 2,
            "beyond the burst, a sample of the flood: {:?}",
            texts(&sent)
        );
        assert!(texts(&sent)
            .iter()
            .any(|t| t.ends_with("STATUSTEXT dropped (rate limit)")));
        // Errors still get through the reserve.
        offer(
            &mut l,
            &mut sent,
            4_000_000,
            MAV_SEVERITY_CRITICAL,
            "camera lost",
        );
        assert_eq!(texts(&sent).last(), Some(&"camera lost"));
        // Quiet again: whatever count is left is reported.
        poll(&mut l, &mut sent, 10_000_000);
        let reported: u64 = texts(&sent)
            .iter()
            .filter_map(|t| t.strip_suffix(" STATUSTEXT dropped (rate limit)"))
            .map(|n| n.parse::<u64>().unwrap())
            .sum();
        assert_eq!(reported, l.dropped(), "every drop is told");
    }

    fn notes(sent: &Sent) -> u64 {
        texts(sent)
            .iter()
            .filter(|t| t.ends_with("(rate limit)"))
            .count() as u64
    }

    #[test]
    fn destinations_and_severities_are_separate_streaks() {
        let mut l = StatusLimiter::default();
        let mut sent = Sent::default();
        let mut emit = |d: Dest, _: MavSeverity, x: &str| sent.0.push((0, d, x.to_string()));
        l.offer(0, Some(0), MAV_SEVERITY_WARNING, "x", &mut emit);
        l.offer(1, Some(1), MAV_SEVERITY_WARNING, "x", &mut emit);
        l.offer(2, Some(1), MAV_SEVERITY_ERROR, "x", &mut emit);
        assert_eq!(sent.0.len(), 3);
        assert_eq!(sent.0[1].1, Some(1));
    }

    #[test]
    fn long_texts_compare_as_sent() {
        let mut l = StatusLimiter::default();
        let mut sent = Sent::default();
        let long = "é".repeat(150);
        offer(&mut l, &mut sent, 0, MAV_SEVERITY_WARNING, &long);
        offer(
            &mut l,
            &mut sent,
            1,
            MAV_SEVERITY_WARNING,
            &format!("{long}!"),
        );
        assert_eq!(sent.0.len(), 1, "same first 200 bytes: a repeat");
        assert_eq!(sent.0[0].2.len(), STATUSTEXT_MAX);
    }
}
