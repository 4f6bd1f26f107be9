//! Freeing replaced parameter sets off the aggregation's critical path.
//!
//! A round replaces every client's stored contribution; freeing ten 400 MB sets returns
//! their pages one by one and took most of the server round (README: `covla bench
//! aggregate`). Nothing reads a replaced set again, so it can be freed while clients train.

use std::thread::JoinHandle;

/// Drops values on a background thread, one batch at a time, so that memory stays bounded
/// by one round's replaced sets.
#[derive(Debug, Default)]
pub struct Reclaimer {
    pending: Option<JoinHandle<()>>,
}

impl Reclaimer {
    /// Frees `items` in the background, once the previous batch is gone. If no thread can be
    /// started they are freed here, before this returns.
    pub fn free<T: Send + 'static>(&mut self, items: Vec<T>) {
        self.wait();
        if items.is_empty() {
            return;
        }
        // On a spawn error the closure, and with it `items`, is dropped inside `spawn`.
        self.pending = std::thread::Builder::new()
            .name("covla-reclaim".into())
            .spawn(move || drop(items))
            .ok();
    }

    /// Blocks until the batch in flight is freed.
    pub fn wait(&mut self) {
        if let Some(h) = self.pending.take() {
            // A panic while dropping plain buffers cannot happen; if it did, the memory is
            // gone either way.
            let _ = h.join();
        }
    }
}

impl Drop for Reclaimer {
    fn drop(&mut self) {
        self.wait();
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::Arc;

    #[test]
    fn frees_every_batch_and_waits_for_the_last() {
        let mut r = Reclaimer::default();
        let first = Arc::new(());
        let second = Arc::new(());
        r.free(vec![Arc::clone(&first)]);
        r.free(vec![Arc::clone(&second), Arc::clone(&second)]);
        // The second call waited for the first batch.
        assert_eq!(Arc::strong_count(&first), 1);
        r.wait();
        assert_eq!(Arc::strong_count(&second), 1);
        r.free(Vec::<Arc<()>>::new());
        assert!(r.pending.is_none());
    }
}
