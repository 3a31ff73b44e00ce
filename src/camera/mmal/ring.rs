//! The preallocated ring between the encoder's buffer callback (a
//! VideoCore thread, which must neither block nor allocate) and the frame
//! thread. Single producer, single consumer, lock-free; the producer wakes
//! the consumer with `Thread::unpark`. Any callback may also raise the
//! ring's [`Alarm`] (an MMAL error event), which ends the consumer's wait.

use std::cell::UnsafeCell;
use std::sync::atomic::{AtomicU32, AtomicUsize, Ordering};
use std::sync::{Arc, OnceLock};
use std::thread::{self, Thread};
use std::time::{Duration, Instant};

/// One buffer as the callback saw it.
#[derive(Debug)]
struct Slot {
    flags: u32,
    pts_us: i64,
    /// Buffers were dropped (ring full) just before this one.
    after_loss: bool,
    /// The payload was longer than the slot and was cut.
    truncated: bool,
    len: usize,
    data: Box<[u8]>,
}

struct Inner {
    slots: Box<[UnsafeCell<Slot>]>,
    /// Slots written (producer side).
    head: AtomicUsize,
    /// Slots read (consumer side).
    tail: AtomicUsize,
    consumer: OnceLock<Thread>,
    /// Buffers dropped because the ring was full.
    overflows: AtomicU32,
    /// The status of the first error event raised (0: none).
    alarm: AtomicU32,
}

impl Inner {
    fn wake(&self) {
        if let Some(t) = self.consumer.get() {
            t.unpark();
        }
    }
}

// SAFETY: a slot is written only by the one producer while it is outside
// [tail, head) and read only by the one consumer while it is inside; head
// and tail are published with release/acquire.
unsafe impl Sync for Inner {}
unsafe impl Send for Inner {}

/// The callback's end of the ring.
pub struct Producer {
    inner: Arc<Inner>,
    lost: bool,
}

/// The frame thread's end of the ring.
pub struct Consumer {
    inner: Arc<Inner>,
}

/// One buffer read from the ring.
#[derive(Debug)]
pub struct Record<'a> {
    /// The MMAL buffer flags.
    pub flags: u32,
    /// The buffer's PTS (µs, VideoCore STC; `TIME_UNKNOWN` if none).
    pub pts_us: i64,
    /// Buffers were lost just before this one.
    pub after_loss: bool,
    /// The payload did not fit and was cut.
    pub truncated: bool,
    /// The payload (empty for buffers whose data is not kept).
    pub data: &'a [u8],
}

/// A ring of `slots` buffers of `bytes` bytes each, allocated now.
pub fn ring(slots: usize, bytes: usize) -> (Producer, Consumer) {
    let slots = (0..slots.max(2))
        .map(|_| {
            UnsafeCell::new(Slot {
                flags: 0,
                pts_us: 0,
                after_loss: false,
                truncated: false,
                len: 0,
                data: vec![0; bytes].into_boxed_slice(),
            })
        })
        .collect();
    let inner = Arc::new(Inner {
        slots,
        head: AtomicUsize::new(0),
        tail: AtomicUsize::new(0),
        consumer: OnceLock::new(),
        overflows: AtomicU32::new(0),
        alarm: AtomicU32::new(0),
    });
    (
        Producer {
            inner: inner.clone(),
            lost: false,
        },
        Consumer { inner },
    )
}

impl Producer {
    /// Copies one buffer in (`data` may be empty) and wakes the consumer.
    /// `false` when the ring is full: the buffer is dropped, and the next
    /// one stored carries `after_loss`. Never blocks or allocates.
    pub fn push(&mut self, flags: u32, pts_us: i64, data: &[u8]) -> bool {
        let inner = &*self.inner;
        let head = inner.head.load(Ordering::Relaxed);
        let tail = inner.tail.load(Ordering::Acquire);
        if head.wrapping_sub(tail) >= inner.slots.len() {
            self.lost = true;
            inner.overflows.fetch_add(1, Ordering::Relaxed);
            return false;
        }
        // SAFETY: slot `head` is outside [tail, head): the consumer does not
        // read it until `head` is published below.
        let slot = unsafe { &mut *inner.slots[head % inner.slots.len()].get() };
        let len = data.len().min(slot.data.len());
        slot.data[..len].copy_from_slice(&data[..len]);
        slot.len = len;
        slot.truncated = len < data.len();
        slot.flags = flags;
        slot.pts_us = pts_us;
        slot.after_loss = std::mem::take(&mut self.lost);
        inner.head.store(head.wrapping_add(1), Ordering::Release);
        inner.wake();
        true
    }
}

/// Raises an error on the ring from any thread (an MMAL callback): the
/// consumer's wait ends at once. Never blocks or allocates.
#[derive(Clone)]
pub struct Alarm {
    inner: Arc<Inner>,
}

impl Alarm {
    /// Records `status` (the first one raised is kept; 0 counts as 1) and
    /// wakes the consumer.
    pub fn raise(&self, status: u32) {
        let _ = self.inner.alarm.compare_exchange(
            0,
            status.max(1),
            Ordering::AcqRel,
            Ordering::Acquire,
        );
        self.inner.wake();
    }
}

impl Consumer {
    /// The handle callbacks raise errors with.
    pub fn alarm(&self) -> Alarm {
        Alarm {
            inner: self.inner.clone(),
        }
    }

    /// The status of the error raised, if one was.
    pub fn alarmed(&self) -> Option<u32> {
        match self.inner.alarm.load(Ordering::Acquire) {
            0 => None,
            s => Some(s),
        }
    }

    /// Buffers dropped so far because the ring was full.
    pub fn overflows(&self) -> u32 {
        self.inner.overflows.load(Ordering::Relaxed)
    }

    /// Hands the oldest buffer to `read`, waiting up to `timeout` for one.
    /// `None` when none came in time, or at once when an error was raised.
    pub fn pop_wait<R>(
        &mut self,
        timeout: Duration,
        read: impl FnOnce(Record<'_>) -> R,
    ) -> Option<R> {
        let inner = &*self.inner;
        let _ = inner.consumer.set(thread::current());
        let deadline = Instant::now() + timeout;
        let tail = inner.tail.load(Ordering::Relaxed);
        while inner.head.load(Ordering::Acquire) == tail {
            if self.alarmed().is_some() {
                return None;
            }
            let left = deadline.saturating_duration_since(Instant::now());
            if left.is_zero() {
                return None;
            }
            thread::park_timeout(left);
        }
        // SAFETY: slot `tail` is inside [tail, head): the producer does not
        // touch it until `tail` moves on below.
        let slot = unsafe { &*inner.slots[tail % inner.slots.len()].get() };
        let out = read(Record {
            flags: slot.flags,
            pts_us: slot.pts_us,
            after_loss: slot.after_loss,
            truncated: slot.truncated,
            data: &slot.data[..slot.len],
        });
        inner.tail.store(tail.wrapping_add(1), Ordering::Release);
        Some(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const NOW: Duration = Duration::ZERO;

    #[test]
    fn buffers_come_out_in_order_with_their_data() {
        let (mut tx, mut rx) = ring(4, 8);
        assert!(tx.push(0x04, 10, &[]));
        assert!(tx.push(0x84, 11, &[1, 2, 3]));
        let a = rx.pop_wait(NOW, |r| (r.flags, r.pts_us, r.data.to_vec()));
        let b = rx.pop_wait(NOW, |r| (r.flags, r.pts_us, r.data.to_vec()));
        assert_eq!(a, Some((0x04, 10, vec![])));
        assert_eq!(b, Some((0x84, 11, vec![1, 2, 3])));
        assert_eq!(rx.pop_wait(NOW, |_| ()), None);
    }

    #[test]
    fn a_full_ring_drops_and_marks_the_next_buffer() {
        let (mut tx, mut rx) = ring(2, 4);
        assert!(tx.push(1, 1, &[]) && tx.push(2, 2, &[]));
        assert!(!tx.push(3, 3, &[]));
        assert_eq!(
            rx.pop_wait(NOW, |r| (r.flags, r.after_loss)),
            Some((1, false))
        );
        assert!(tx.push(4, 4, &[]));
        assert_eq!(
            rx.pop_wait(NOW, |r| (r.flags, r.after_loss)),
            Some((2, false))
        );
        assert_eq!(
            rx.pop_wait(NOW, |r| (r.flags, r.after_loss)),
            Some((4, true))
        );
        assert_eq!(rx.overflows(), 1);
    }

    #[test]
    fn an_alarm_from_another_thread_ends_the_wait_with_its_status() {
        let (_tx, mut rx) = ring(2, 1);
        let alarm = rx.alarm();
        assert_eq!(rx.alarmed(), None);
        let raiser = thread::spawn(move || {
            thread::sleep(Duration::from_millis(20));
            alarm.raise(7);
            alarm.raise(9);
        });
        let start = Instant::now();
        assert_eq!(rx.pop_wait(Duration::from_secs(5), |_| ()), None);
        assert!(start.elapsed() < Duration::from_secs(4));
        raiser.join().expect("raiser");
        assert_eq!(rx.alarmed(), Some(7), "the first status is kept");
    }

    #[test]
    fn long_payloads_are_cut_and_marked() {
        let (mut tx, mut rx) = ring(2, 2);
        tx.push(0x84, 0, &[1, 2, 3]);
        assert_eq!(
            rx.pop_wait(NOW, |r| (r.data.to_vec(), r.truncated)),
            Some((vec![1, 2], true))
        );
    }

    #[test]
    fn the_consumer_wakes_for_a_buffer_from_another_thread() {
        let (mut tx, mut rx) = ring(4, 4);
        let producer = thread::spawn(move || {
            for i in 0..100 {
                while !tx.push(0x04, i, &[i as u8]) {
                    thread::yield_now();
                }
            }
        });
        let mut got = Vec::new();
        while got.len() < 100 {
            let r = rx.pop_wait(Duration::from_secs(5), |r| (r.pts_us, r.data[0]));
            got.push(r.expect("a buffer within 5 s"));
        }
        producer.join().expect("producer");
        assert!(got
            .iter()
            .enumerate()
            .all(|(i, &(t, d))| t == i as i64 && d == i as u8));
    }

    #[test]
    fn waiting_gives_up_after_the_timeout() {
        let (_tx, mut rx) = ring(2, 1);
        let start = Instant::now();
        assert_eq!(rx.pop_wait(Duration::from_millis(30), |_| ()), None);
        assert!(start.elapsed() >= Duration::from_millis(30));
    }
}
