# Regenerate with: cd crates/covla-report/tests/data && python make_tb_golden.py (needs `pip install tensorboard`).
# Golden event file framed by TensorBoard's own RecordWriter from its own Event protos.
from tensorboard.compat.proto import event_pb2, summary_pb2
from tensorboard.summary.writer.record_writer import RecordWriter
with open("tb_golden.tfevents", "wb") as f:
    w = RecordWriter(f)
    w.write(event_pb2.Event(wall_time=1700000000.25, file_version="brain.Event:2").SerializeToString())
    w.write(event_pb2.Event(wall_time=1700000001.5, step=3, summary=summary_pb2.Summary(value=[
        summary_pb2.Summary.Value(tag="loss", simple_value=0.5)])).SerializeToString())
    w.write(event_pb2.Event(wall_time=1700000002.75, step=300, summary=summary_pb2.Summary(value=[
        summary_pb2.Summary.Value(tag="train/loss", simple_value=-1.25),
        summary_pb2.Summary.Value(tag="eval/success", simple_value=0.875)])).SerializeToString())
    w.flush()
