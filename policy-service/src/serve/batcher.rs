//! A bounded queue that hands out batches: the oldest waiting item and those behind it, once the
//! batch is full or the oldest has waited `max_wait`.
//!
//! This is what lets requests from different robots share one forward pass: the inference worker
//! takes a batch, runs it, and while it runs the next batch fills up. With `max_wait = 0` a batch
//! is whatever is waiting when the worker becomes free, so batching never adds latency to a lone
//! request; a positive `max_wait` trades a little latency for fuller batches.
//!
//! Items leave in order of urgency: [`BatchQueue::push`] uses the arrival time (first in, first
//! out), [`BatchQueue::push_by`] a deadline the caller gives (earliest deadline first).

use std::collections::VecDeque;
use std::sync::{Condvar, Mutex, MutexGuard};
use std::time::{Duration, Instant};

/// An item and when it joined the queue.
#[derive(Debug)]
pub struct Queued<T> {
    pub item: T,
    pub enqueued: Instant,
    /// The ordering key: items with earlier urgency leave first, ties in arrival order.
    pub urgency: Instant,
}

/// Why an item was not queued; the item comes back so its sender can answer it.
#[derive(Debug)]
pub enum PushError<T> {
    /// The queue holds `capacity` items.
    Full(T),
    /// The queue was closed (the service is stopping).
    Closed(T),
}

struct State<T> {
    items: VecDeque<Queued<T>>,
    closed: bool,
}

/// A multi-producer, multi-consumer queue with batch pops.
pub struct BatchQueue<T> {
    state: Mutex<State<T>>,
    ready: Condvar,
    capacity: usize,
}

impl<T> BatchQueue<T> {
    /// An empty queue that refuses items beyond `capacity`.
    pub fn new(capacity: usize) -> Self {
        BatchQueue {
            state: Mutex::new(State {
                items: VecDeque::new(),
                closed: false,
            }),
            ready: Condvar::new(),
            capacity,
        }
    }

    fn lock(&self) -> MutexGuard<'_, State<T>> {
        // Every critical section is a single push or drain, so a poisoned lock is consistent.
        self.state.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Queues an item behind everything queued so far, or gives it back when full or closed.
    pub fn push(&self, item: T) -> Result<(), PushError<T>> {
        self.push_by(item, Instant::now())
    }

    /// Queues an item ahead of every item less urgent than `urgency` (behind those as urgent),
    /// or gives it back when full or closed.
    pub fn push_by(&self, item: T, urgency: Instant) -> Result<(), PushError<T>> {
        let mut s = self.lock();
        if s.closed {
            return Err(PushError::Closed(item));
        }
        if s.items.len() >= self.capacity {
            return Err(PushError::Full(item));
        }
        let at = s.items.partition_point(|q| q.urgency <= urgency);
        s.items.insert(
            at,
            Queued {
                item,
                enqueued: Instant::now(),
                urgency,
            },
        );
        drop(s);
        self.ready.notify_all();
        Ok(())
    }

    /// How many queued items would leave before one pushed now with `urgency`.
    pub fn ahead_of(&self, urgency: Instant) -> usize {
        self.lock().items.partition_point(|q| q.urgency <= urgency)
    }

    /// Blocks until an item is waiting, then returns up to `max` items, oldest first, after
    /// waiting until `max` are there or the oldest has waited `max_wait`. Returns `None` once the
    /// queue is closed and empty.
    pub fn pop_batch(&self, max: usize, max_wait: Duration) -> Option<Vec<Queued<T>>> {
        let max = max.max(1);
        let mut s = self.lock();
        loop {
            if !s.items.is_empty() {
                break;
            }
            if s.closed {
                return None;
            }
            s = self.ready.wait(s).unwrap_or_else(|e| e.into_inner());
        }
        let deadline = s.items[0].enqueued + max_wait;
        while s.items.len() < max && !s.closed {
            let now = Instant::now();
            if now >= deadline {
                break;
            }
            s = self
                .ready
                .wait_timeout(s, deadline - now)
                .unwrap_or_else(|e| e.into_inner())
                .0;
        }
        let n = s.items.len().min(max);
        Some(s.items.drain(..n).collect())
    }

    /// Items waiting now.
    pub fn len(&self) -> usize {
        self.lock().items.len()
    }

    /// Whether nothing is waiting.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Refuses new items and wakes every waiting consumer; queued items are still handed out.
    pub fn close(&self) {
        self.lock().closed = true;
        self.ready.notify_all();
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::Arc;
    use std::thread;

    #[test]
    fn batches_fill_up_to_max_in_order() {
        let q = BatchQueue::new(10);
        for i in 0..5 {
            q.push(i).unwrap();
        }
        let b: Vec<i32> = q
            .pop_batch(3, Duration::from_secs(5))
            .unwrap()
            .into_iter()
            .map(|x| x.item)
            .collect();
        assert_eq!(b, [0, 1, 2]);
        let b: Vec<i32> = q
            .pop_batch(3, Duration::ZERO)
            .unwrap()
            .into_iter()
            .map(|x| x.item)
            .collect();
        assert_eq!(b, [3, 4]);
    }

    #[test]
    fn urgent_items_leave_first_ties_in_arrival_order() {
        let q = BatchQueue::new(10);
        let t = Instant::now();
        let at = |ms| t + Duration::from_millis(ms);
        q.push_by("late", at(300)).unwrap();
        q.push_by("soon", at(100)).unwrap();
        q.push_by("soon-too", at(100)).unwrap();
        q.push_by("middle", at(200)).unwrap();
        assert_eq!(q.ahead_of(at(100)), 2);
        assert_eq!(q.ahead_of(at(150)), 2);
        assert_eq!(q.ahead_of(at(400)), 4);
        let order: Vec<&str> = q
            .pop_batch(4, Duration::ZERO)
            .unwrap()
            .into_iter()
            .map(|x| x.item)
            .collect();
        assert_eq!(order, ["soon", "soon-too", "middle", "late"]);
    }

    #[test]
    fn a_partial_batch_leaves_after_max_wait() {
        let q = BatchQueue::new(10);
        q.push(1).unwrap();
        let t = Instant::now();
        let b = q.pop_batch(4, Duration::from_millis(30)).unwrap();
        assert_eq!(b.len(), 1);
        assert!(
            t.elapsed() >= Duration::from_millis(25),
            "waited {:?}",
            t.elapsed()
        );
    }

    #[test]
    fn late_items_join_the_waiting_batch() {
        let q = Arc::new(BatchQueue::new(10));
        q.push(0).unwrap();
        let q2 = q.clone();
        let producer = thread::spawn(move || {
            for i in 1..4 {
                thread::sleep(Duration::from_millis(5));
                q2.push(i).unwrap();
            }
        });
        // Generous max_wait: the batch must leave as soon as it is full, not at the deadline.
        let t = Instant::now();
        let b = q.pop_batch(4, Duration::from_secs(10)).unwrap();
        producer.join().unwrap();
        assert_eq!(b.len(), 4);
        assert!(t.elapsed() < Duration::from_secs(5));
    }

    #[test]
    fn full_and_closed_queues_give_items_back() {
        let q = BatchQueue::new(2);
        q.push(1).unwrap();
        q.push(2).unwrap();
        assert!(matches!(q.push(3), Err(PushError::Full(3))));
        q.close();
        assert!(matches!(q.push(4), Err(PushError::Closed(4))));
        assert_eq!(q.pop_batch(8, Duration::from_secs(1)).unwrap().len(), 2);
        assert!(q.pop_batch(8, Duration::from_secs(1)).is_none());
    }

    #[test]
    fn close_wakes_a_blocked_consumer() {
        let q = Arc::new(BatchQueue::<u8>::new(2));
        let q2 = q.clone();
        let consumer = thread::spawn(move || q2.pop_batch(1, Duration::ZERO).is_none());
        thread::sleep(Duration::from_millis(20));
        q.close();
        assert!(consumer.join().unwrap());
    }
}
