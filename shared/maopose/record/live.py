"""A live Foxglove view: a WebSocket server (foxglove-sdk) carrying the drawn channels of a run."""

import json

import foxglove


class LiveView:
    def __init__(self, host="127.0.0.1", port=8765, topics=(), json_topics=()):
        """`topics`: (topic, message type) pairs, `json_topics`: (topic, JSON schema) pairs,
        advertised from the start; others when first logged."""
        self.context = foxglove.Context()  # our own: nothing else logs to this server
        self.server = foxglove.start_server(name="maopose", host=host, port=port, context=self.context)
        self.port = self.server.port
        self.channels = {}
        for topic, kind in topics:
            self._channel(topic, kind)
        for topic, schema_json in json_topics:
            self._json_channel(topic, schema_json)

    def _channel(self, topic, kind):
        def schema():  # built once, when the channel opens: log() asks for the channel per message
            s = kind.get_schema()
            return foxglove.Schema(name=s.name, encoding=s.encoding, data=bytes(s.data))
        return self._open(topic, schema, "protobuf")

    def _json_channel(self, topic, schema_json):
        return self._open(topic, lambda: foxglove.Schema(name=schema_json["title"], encoding="jsonschema",
                                                          data=json.dumps(schema_json).encode()), "json")

    def _open(self, topic, schema, message_encoding):
        """The topic's channel, opened with schema() on first use."""
        channel = self.channels.get(topic)
        if channel is None:
            channel = self.channels[topic] = foxglove.Channel(topic, schema=schema(), message_encoding=message_encoding,
                                                              context=self.context)
        return channel

    def log_json(self, topic, schema_json, value, log_ns):
        channel = self._json_channel(topic, schema_json)
        if channel.has_sinks():
            channel.log(json.dumps(value).encode(), log_time=log_ns)

    def log(self, topic, message, log_ns):
        channel = self._channel(topic, type(message))
        if channel.has_sinks():  # encode only while someone watches
            channel.log(message.encode(), log_time=log_ns)

    def close(self):
        self.server.stop()
