"""The ground-station end of the link: mission files, the mission-protocol client, and the pymavlink
ground station behind `quadpilot gcs` and `quadpilot fly`."""
