"""Key expressions of the reflexnav bus, named once.

Every key lives under an optional namespace prefix ``<ns>/`` (one robot = one
namespace). With the default empty namespace the keys are exactly the ones in
the design: ``frames/equirect``, ``scores/clip``, ``cmd/velocity``, ...
A namespace of ``*`` addresses every robot at once, whatever its namespace's
depth (a scorer serving a fleet subscribes to ``**/frames/equirect``, which
matches ``frames/equirect``, ``robot1/frames/equirect`` and
``fleet/robot1/frames/equirect``, and answers under each robot's prefix); its
own liveliness token belongs to no robot (``health/<service>/<id>``).
"""

from __future__ import annotations

import re
from dataclasses import dataclass

FRAMES_EQUIRECT = "frames/equirect"
FRAMES_FISHEYE = "frames/fisheye"
SCORES_CLIP = "scores/clip"
SCORES_DETIC = "scores/detic"
DETECTIONS_DETIC = "detections/detic"
CMD_INSTRUCTION = "cmd/instruction"
CMD_VELOCITY = "cmd/velocity"
CMD_ESTOP = "cmd/estop"
SENSORS_SCAN = "sensors/scan"
STATE_ODOM = "state/odom"
HEALTH = "health"
#: Queryables answering each running service's counters (dropped payloads per key): ``stats/<service>/<id>``.
STATS = "stats"
#: What an acting service holds, answered under its own identity: ``held/base/<id>/estop`` (the e-stop the
#: base obeys), ``held/fusion/<id>/instruction`` (the instruction fusion drives by). ``reflexnav estop`` and
#: ``say`` confirm from these alone, and the router's access-control list lets only the base and fusion
#: answer them, so no other process (the router's own holder included) can confirm on their behalf.
HELD = "held"
#: Liveliness tokens of services that are ready (``ready/<service>/<id>``): a scorer once its model is loaded,
#: the others once started; ``health/...`` says only that the process is alive.
READY = "ready"

#: Every data key of the design (health tokens excluded), in a stable order.
ALL_KEYS: tuple[str, ...] = (
    FRAMES_EQUIRECT,
    SCORES_CLIP,
    SCORES_DETIC,
    DETECTIONS_DETIC,
    CMD_INSTRUCTION,
    CMD_VELOCITY,
    CMD_ESTOP,
    SENSORS_SCAN,
    STATE_ODOM,
)

_CHUNK = re.compile(r"^[A-Za-z0-9_.\-]+$")


def validate_namespace(ns: str) -> str:
    """Return ``ns`` without surrounding slashes, or raise ValueError.

    A namespace is zero or more ``/``-separated chunks of letters, digits,
    ``_ . -``, or the single wildcard ``*`` (all robots).
    """
    ns = ns.strip().strip("/")
    if ns in ("", "*"):
        return ns
    for chunk in ns.split("/"):
        if not _CHUNK.match(chunk):
            raise ValueError(
                f"namespace {ns!r}: chunk {chunk!r} must be letters, digits, '_', '.', '-' (or the whole namespace '*')"
            )
    return ns


@dataclass(frozen=True)
class Keys:
    """The concrete key expressions for one namespace."""

    namespace: str = ""

    def __post_init__(self) -> None:
        object.__setattr__(self, "namespace", validate_namespace(self.namespace))

    @property
    def wildcard(self) -> bool:
        """Whether this addresses every robot (the namespace ``*``)."""
        return self.namespace == "*"

    def key(self, name: str) -> str:
        """``name`` under this namespace (``name`` itself when it is empty; any depth for ``*``)."""
        if self.wildcard:
            return name if name.startswith("**") else f"**/{name}"
        return f"{self.namespace}/{name}" if self.namespace else name

    def namespace_of(self, key: str, name: str) -> str:
        """The namespace part of a concrete ``key`` ending in ``name``.

        Used by a wildcard subscriber (namespace ``*``) to answer under the
        robot's own prefix. Raises ValueError when ``key`` does not end in ``name``.
        """
        if key == name:
            return ""
        suffix = "/" + name
        if not key.endswith(suffix):
            raise ValueError(f"key {key!r} does not end in {name!r}")
        return key[: -len(suffix)]

    @property
    def frames_equirect(self) -> str:
        return self.key(FRAMES_EQUIRECT)

    @property
    def frames_fisheye(self) -> str:
        return self.key(FRAMES_FISHEYE)

    @property
    def scores_clip(self) -> str:
        return self.key(SCORES_CLIP)

    @property
    def scores_detic(self) -> str:
        return self.key(SCORES_DETIC)

    @property
    def detections_detic(self) -> str:
        return self.key(DETECTIONS_DETIC)

    @property
    def cmd_instruction(self) -> str:
        return self.key(CMD_INSTRUCTION)

    @property
    def cmd_velocity(self) -> str:
        return self.key(CMD_VELOCITY)

    @property
    def cmd_estop(self) -> str:
        return self.key(CMD_ESTOP)

    @property
    def sensors_scan(self) -> str:
        return self.key(SENSORS_SCAN)

    @property
    def state_odom(self) -> str:
        return self.key(STATE_ODOM)

    def health(self, service: str, instance: str) -> str:
        """Liveliness token of one running service instance."""
        for part, what in ((service, "service"), (instance, "instance id")):
            if not _CHUNK.match(part):
                raise ValueError(f"health token: {what} {part!r} must be letters, digits, '_', '.', '-'")
        return self._health(f"{service}/{instance}")

    def replicas(self, service: str) -> str:
        """The tokens of every running instance of ``service`` under this namespace (its replicas)."""
        if not _CHUNK.match(service):
            raise ValueError(f"health token: service {service!r} must be letters, digits, '_', '.', '-'")
        return self._health(f"{service}/*")

    def _health(self, rest: str) -> str:
        # A fleet-wide process (namespace '*') belongs to no robot: its token carries no namespace.
        return f"{HEALTH}/{rest}" if self.wildcard else self.key(f"{HEALTH}/{rest}")

    @property
    def health_all(self) -> str:
        return self.key(f"{HEALTH}/**")

    def held(self, service: str, instance: str, what: str) -> str:
        """Where one running service answers with what it holds (``what``: ``estop``, ``instruction``)."""
        self.health(service, instance)  # the same rules for the parts
        return self.key(f"{HELD}/{service}/{instance}/{what}")

    def held_by(self, service: str, what: str) -> str:
        """What every running instance of ``service`` holds (a query's key)."""
        return self.key(f"{HELD}/{service}/*/{what}")

    @property
    def held_all(self) -> str:
        return self.key(f"{HELD}/**")

    def ready(self, service: str, instance: str) -> str:
        """Liveliness token of one service instance that is ready (like its health token)."""
        self.health(service, instance)
        rest = f"{READY}/{service}/{instance}"
        return rest if self.wildcard else self.key(rest)

    @property
    def ready_all(self) -> str:
        return self.key(f"{READY}/**")

    def stats(self, service: str, instance: str) -> str:
        """Where one running service instance answers with its counters (like its health token)."""
        self.health(service, instance)  # the same rules for the parts
        rest = f"{STATS}/{service}/{instance}"
        return rest if self.wildcard else self.key(rest)

    @property
    def stats_all(self) -> str:
        return self.key(f"{STATS}/**")


def is_concrete(key: str) -> bool:
    """Whether ``key`` names one key, not a set (no ``*``, ``**`` or ``$*`` in it)."""
    return "*" not in key


def key_matches(pattern: str, key: str) -> bool:
    """Whether concrete ``key`` is matched by zenoh key expression ``pattern``.

    Supports the wildcards the project uses: ``*`` (exactly one chunk) and
    ``**`` (zero or more chunks). Used by the in-memory bus; the real bus lets
    zenoh decide.
    """
    return _match(pattern.split("/"), key.split("/"))


def _match(pat: list[str], key: list[str]) -> bool:
    if not pat:
        return not key
    head, rest = pat[0], pat[1:]
    if head == "**":
        return any(_match(rest, key[i:]) for i in range(len(key) + 1))
    if not key:
        return False
    if head == "*" or head == key[0]:
        return _match(rest, key[1:])
    return False


#: The simulator's ground truth (services/sim): the robot's pose and what each frame shows, stamped with
#: the frame's seq (SimTruth). Not a key of the robot: only the simulator publishes it, and only the
#: simulation stand-ins, the evaluation and the demo read it.
SIM_TRUTH = "sim/truth"
