"""
Checks of the input of ``kc_bag process`` that the bag as a whole fails: a topic with no
message, several channels of the input topic that a bag without index gives out of
log-time order (README, Inputs it refuses).
"""

from mcap.records import Channel
from mcap.stream_reader import StreamReader

from kc_ros.core.errors import BagError


class NoFramesError(BagError):
    """The input topic of ``kc_bag process`` holds no message: nothing to process."""


def no_frames(path, topic, topics):
    """The message of a `NoFramesError`: the topics the bag holds, with their counts."""
    held = ', '.join(f'{name} ({info.message_count})' for name, info in sorted(topics.items()))
    return (f'{path}: no message on the input topic {topic}; the bag holds {held} (messages); '
            f'choose the marker topic with --input-topic')


class LogOrder:
    """
    Refuse input frames that a bag without index gives out of log-time order.

    A bag with a message index is read in log-time order: the messages of several channels
    of one topic are merged by log time. One without is read in file order, so the frames
    of two channels of the input topic written one after the other would come out of
    order: that is refused (`BagError` naming the channels), not processed in file order.
    One channel's messages keep the order it wrote them in.
    """

    def __init__(self, path, topic, indexed):
        self.path, self.topic, self.indexed = path, topic, indexed
        self.last, self.channels = None, None

    def check(self, log_ns):
        """Take the log time of the next input frame; raise `BagError` as the class says."""
        if self.indexed or self.last is None or log_ns >= self.last:
            self.last = log_ns if self.last is None else max(self.last, log_ns)
            return
        if self.channels is None:
            self.channels = _channel_ids(self.path, self.topic)
        if len(self.channels) > 1:
            raise BagError(
                f'{self.path}: topic {self.topic} has {len(self.channels)} channels (ids '
                f'{", ".join(map(str, self.channels))}) and the bag has no message index, '
                f'so they are read in file order, and a frame logged at {log_ns} ns comes '
                f'after one logged at {self.last} ns; write the bag with its summary '
                f'(statistics and chunk indexes) or with one channel per topic')


def _channel_ids(path, topic):
    """Ids of the channels of ``topic`` in an MCAP file (one pass over its records)."""
    with open(path, 'rb') as f:
        return sorted({r.id for r in StreamReader(f).records
                       if isinstance(r, Channel) and r.topic == topic})
