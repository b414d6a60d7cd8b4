"""The operator side: hand tracking, the hand model and gestures, workspace zones, the state machine,
the operator's motion and its kinematics, AI control, the cooperation loop, run logs and their
reports, the panel widget and the demo's scripted operator. The `mimir` command is above it, in mimir."""
