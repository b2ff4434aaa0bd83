"""Live closed-loop rollouts (docs/rollout.md): the runner (``runner``, its inference thread in
``planner``), safety filter, e-stop and watchdog (``safety``), the robot bridge (``bridge``: the
WebSocket + msgpack server, re-exporting the ``BridgeEnv`` client of ``bridge_client``; constants
in ``protocol``, wire encoding in ``codec``, the token file in ``bridge_token``), robot drivers (``drivers``), recording into
the native episode store (``recorder``), controllers (``controllers``: sync / async policy
inference, scripted expert), latest-wins publishing to viewers (``publish``), the workbench
server's rollout service and API routes (``service``) and the ``workbench rollout`` /
``workbench bridge`` commands (``cli``). The protocol is written down in docs/rollout.md.
"""
