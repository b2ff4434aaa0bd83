"""Live closed-loop rollouts (DESIGN.md section 9): the runner (``runner``), safety filter, e-stop
and watchdog (``safety``), the robot bridge (``bridge``: WebSocket + msgpack, server and the
``BridgeEnv`` client; wire encoding in ``codec``), robot drivers (``drivers``), recording into
the native episode store (``recorder``), controllers (``controllers``: sync / async policy
inference, scripted expert), latest-wins publishing to viewers (``publish``), the workbench
server's rollout service and API routes (``service``) and the ``workbench rollout`` /
``workbench bridge`` commands (``cli``). The protocol is written down in docs/rollout.md.
"""
