"""A user script on the Buzz-like API: every robot learns the largest id in the swarm.

swarmlink run ghedini-2017 --set mode=script --set script=examples/max_flood.py:MaxFlood
"""


class MaxFlood:
    """Max-consensus by flooding; also drifts toward the neighbours' centroid."""

    def init(self, robot):
        self.best = robot.id
        self.heard_from = set()
        robot.neighbors.listen("best", self.on_best)

    def on_best(self, topic, value, rid):
        self.heard_from.add(rid)  # rid is the immediate sender, not the originator
        self.best = max(self.best, int(value))

    def step(self, robot):
        robot.neighbors.broadcast("best", self.best)
        robot.vars["best"] = self.best
        n = robot.neighbors.count()
        if n:
            import math

            east = robot.neighbors.reduce(
                lambda rid, nb, acc: acc + nb.distance * math.sin(nb.azimuth), 0.0
            )
            north = robot.neighbors.reduce(
                lambda rid, nb, acc: acc + nb.distance * math.cos(nb.azimuth), 0.0
            )
            robot.set_velocity(0.05 * east / n, 0.05 * north / n)
