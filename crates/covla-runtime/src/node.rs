//! The client side of a round, shared by the simulation and the deployed `covla client`: decode
//! the broadcast, run the strategy's client half on a device worker, encode the upload.
//!
//! Clients time-share devices: a [`DeviceWorker`] holds one model per device, and each
//! [`ClientNode`] keeps its own state (local parameters x_i, optimiser moments, schedule step,
//! data position, strategy state such as duals) on the host between turns. A turn loads that
//! state onto the worker, trains, and takes it back, so ten clients fit where one model does.

use std::collections::BTreeMap;
use std::time::Instant;

use covla_fed::{ClientStrategy, LocalTrainer, StrategyState};
use covla_params::ParamSet;
use covla_params::st::Limits;
use covla_policies::nn::Device;
use covla_policies::smolvla::Batch;
use covla_policies::train::{BatchSource, VlaTrainer};

use crate::protocol::{ResultMsg, TaskMsg, decode_broadcast, encode_upload_as};
use crate::source::DatasetSource;
use crate::{Result, RuntimeError};

/// The batch source slot of a worker: the client whose turn it is lends its source.
#[derive(Debug, Default)]
pub struct SourceSlot(pub Option<DatasetSource>);

impl BatchSource for SourceSlot {
    fn next_batch(&mut self) -> covla_policies::Result<Batch> {
        match &mut self.0 {
            Some(s) => s.next_batch(),
            None => Err(covla_policies::PolicyError::Input("no client holds this worker".into())),
        }
    }

    fn num_samples(&self) -> u64 {
        self.0.as_ref().map_or(0, BatchSource::num_samples)
    }
}

/// One model on one device, trained by whichever client's turn it is.
#[derive(Debug)]
pub struct DeviceWorker {
    /// Device.
    pub device: Device,
    /// The model, its optimiser and the lent source.
    pub trainer: VlaTrainer<SourceSlot>,
}

/// A federated client's persistent state, kept on the host between turns.
pub struct ClientNode {
    /// Index in the federation.
    pub id: usize,
    /// The strategy's client half (duals, relaxed iterates, ...).
    pub strategy: Box<dyn ClientStrategy>,
    /// The client's data.
    pub source: Option<DatasetSource>,
    /// Local parameters x_i (trainable variables).
    pub params: ParamSet,
    /// Optimiser moments and schedule step.
    pub trainer_state: StrategyState,
    /// Training samples.
    pub num_samples: u64,
}

impl std::fmt::Debug for ClientNode {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ClientNode")
            .field("id", &self.id)
            .field("samples", &self.num_samples)
            .finish()
    }
}

impl ClientNode {
    /// Runs one task on `worker`: the broadcast is decoded from bytes and the upload encoded
    /// to bytes in the task's upload dtype, as over the network. On error the node's state is left as before the turn.
    pub fn handle(&mut self, task: &TaskMsg, worker: &mut DeviceWorker) -> Result<ResultMsg> {
        let dtype = task.upload_dtype;
        self.handle_with(task, worker, |up, _| Ok((encode_upload_as(up, dtype), BTreeMap::new())))
    }

    /// [`ClientNode::handle`] with the upload encoded by `encode` (given the upload and the
    /// broadcast it answers; it returns the payload and metrics to report beside it), as a
    /// secure-aggregation round masks it. An encoding error leaves the trained state.
    pub fn handle_with(
        &mut self,
        task: &TaskMsg,
        worker: &mut DeviceWorker,
        encode: impl FnOnce(
            &covla_fed::Upload,
            &covla_fed::Broadcast,
        ) -> Result<(Vec<u8>, BTreeMap<String, f64>)>,
    ) -> Result<ResultMsg> {
        let t0 = Instant::now();
        if task.client != self.id {
            return Err(RuntimeError::Protocol(format!(
                "client {} received a task addressed to client {}",
                self.id, task.client
            )));
        }
        let bc = decode_broadcast(&task.payload, Limits::default())?;
        if bc.round != task.round {
            return Err(RuntimeError::Protocol(format!(
                "client {}: task for round {} carries a broadcast of round {}",
                self.id, task.round, bc.round
            )));
        }
        worker.trainer.load(&self.params).map_err(|e| RuntimeError::Train(e.to_string()))?;
        worker.trainer.load_trainer_state(&self.trainer_state)?;
        worker.trainer.source.0 = self.source.take();
        let t1 = Instant::now();
        let out = self.strategy.run_round(&bc, &mut worker.trainer, task.steps);
        let train_s = t1.elapsed().as_secs_f64();
        // The source goes back whatever happened, so a failed turn loses no data position.
        self.source = worker.trainer.source.0.take();
        let up = out?;
        self.params = worker.trainer.params().map_err(|e| RuntimeError::Train(e.to_string()))?;
        self.trainer_state = worker.trainer.trainer_state()?;
        let t2 = Instant::now();
        let (payload, extra) = encode(&up, &bc)?;
        let mut metrics: BTreeMap<String, f64> = up.metrics.clone();
        metrics.extend(extra);
        metrics.insert("time_train_s".into(), train_s);
        metrics.insert("time_codec_s".into(), (t1 - t0).as_secs_f64() + t2.elapsed().as_secs_f64());
        Ok(ResultMsg { round: task.round, payload, metrics })
    }

    /// Everything the node keeps, as one state: the strategy's sets under `strategy.`, the
    /// optimiser's under `trainer.`, x_i as `params`, and the data position.
    pub fn state(&self) -> Result<StrategyState> {
        let mut st = StrategyState::default();
        let s = self.strategy.state()?;
        for (k, v) in s.sets {
            st.sets.insert(format!("strategy.{k}"), v);
        }
        for (k, v) in s.scalars {
            st.scalars.insert(format!("strategy.{k}"), v);
        }
        for (k, v) in &self.trainer_state.sets {
            st.sets.insert(format!("trainer.{k}"), v.clone());
        }
        for (k, v) in &self.trainer_state.scalars {
            st.scalars.insert(format!("trainer.{k}"), *v);
        }
        st.sets.insert("params".into(), self.params.clone());
        if let Some(src) = &self.source {
            let (epoch, consumed) = src.position();
            st.scalars.insert("data.epoch".into(), epoch as f64);
            st.scalars.insert("data.consumed".into(), consumed as f64);
        }
        Ok(st)
    }

    /// Restores [`ClientNode::state`] output.
    pub fn restore(&mut self, st: &StrategyState) -> Result<()> {
        let pick = |prefix: &str| {
            let mut out = StrategyState::default();
            for (k, v) in &st.sets {
                if let Some(n) = k.strip_prefix(prefix) {
                    out.sets.insert(n.to_owned(), v.clone());
                }
            }
            for (k, v) in &st.scalars {
                if let Some(n) = k.strip_prefix(prefix) {
                    out.scalars.insert(n.to_owned(), *v);
                }
            }
            out
        };
        let params = st.sets.get("params").ok_or_else(|| {
            RuntimeError::Checkpoint(format!("client {}: state lacks `params`", self.id))
        })?;
        params.check_layout(&self.params.spec(), &format!("client {} checkpoint", self.id))?;
        self.strategy.restore(&pick("strategy."))?;
        self.trainer_state = pick("trainer.");
        self.params = params.clone();
        if let Some(src) = &mut self.source {
            let epoch = st.scalars.get("data.epoch").copied().unwrap_or(0.0) as u64;
            let consumed = st.scalars.get("data.consumed").copied().unwrap_or(0.0) as usize;
            src.seek(epoch, consumed);
        }
        Ok(())
    }
}
