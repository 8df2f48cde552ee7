"""Every key expression of the bus, in one place: nothing else spells a key."""

from dataclasses import dataclass

DEFAULT_PREFIX = "maopose"


@dataclass(frozen=True)
class Keys:
    prefix: str = DEFAULT_PREFIX

    def frame(self, camera="*"):
        return f"{self.prefix}/frame/{camera}"

    @property
    def truth(self):
        return f"{self.prefix}/truth"

    def pose2d(self, camera="*"):
        return f"{self.prefix}/pose2d/{camera}"

    def feature(self, camera="*"):
        return f"{self.prefix}/feature/{camera}"

    def ready(self, agent="*"):
        return f"{self.prefix}/agent/{agent}/ready"

    def plan(self, agent="*"):
        return f"{self.prefix}/agent/{agent}/plan"

    def planned(self, agent="*"):
        return f"{self.prefix}/agent/{agent}/planned"

    @property
    def drones(self):
        """the drones' world: where each drone flew this tick"""
        return f"{self.prefix}/drones"

    @property
    def commit(self):
        return f"{self.prefix}/commit"

    @property
    def pose3d(self):
        return f"{self.prefix}/pose3d"

    @property
    def quality(self):
        return f"{self.prefix}/quality"

    @property
    def eval(self):
        return f"{self.prefix}/eval"

    @property
    def world_state(self):
        """queryable: the world's last captured tick and the cameras' viewpoints (a restarted
        coordinator resumes from it)"""
        return f"{self.prefix}/world/state"

    def alive(self, service="*", ident="*"):
        return f"{self.prefix}/alive/{service}/{ident}"

    def kind_of(self, key):
        """The message kind carried on a concrete key ('frame', 'plan_reply', ...), or None."""
        prefix = self.prefix.split("/")
        parts = str(key).split("/")
        if parts[:len(prefix)] != prefix:
            return None
        parts = parts[len(prefix):]
        if len(parts) == 2 and parts[0] in ("frame", "pose2d", "feature"):
            return parts[0]
        if len(parts) == 3 and parts[0] == "agent":
            return {"ready": "ready", "plan": "plan_reply", "planned": "planned"}.get(parts[2])
        if len(parts) == 1 and parts[0] in ("truth", "commit", "pose3d", "quality", "eval", "drones"):
            return parts[0]
        if parts == ["world", "state"]:
            return "world_state"
        return None
