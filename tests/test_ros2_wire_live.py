"""Live ROS 2 interop on loopback: a Python Cyclone DDS participant and a Rust
ros2-client node exchange a 224x224 Image and a Twist both ways and see each
other's node names, on a domain of the test's own."""

from visdyn_bridge.wire_check import NAMESPACE, PEER, run_exchange


def test_python_and_rust_nodes_exchange_image_and_twist_and_see_each_other(rust_bin, domain_id):
    r = run_exchange(str(rust_bin("visdyn_wire_probe")), domain_id, timeout_s=25)
    s = r.probe_summary
    detail = f"{s}\n{r.probe_stderr[-2000:]}"
    assert s.get("event") == "summary", f"no summary from the probe: {detail}"
    assert s["got_image"], f"Rust received no valid image: {detail}"
    assert s["got_twist"], f"Rust received no valid twist: {detail}"
    assert s["saw_peer"] and f"{NAMESPACE}/{PEER}" in s["nodes"], f"Rust did not see {PEER}: {s}"
    assert s["errors"] == 0 and r.probe_returncode == 0, detail
    assert not r.errors, r.errors
    assert r.images_ok > 0, "Python received no image from Rust"
    assert r.twists_ok > 0, "Python received no twist from Rust"
    assert r.saw_probe, "Python did not see the Rust node's name"
    assert r.ok
