"""`--bus auto` prefers SocketCAN, then udp_multicast, then virtual, and says why; explicit buses are checked."""

import pytest

from amber_hil.loop.bus_select import (
    BusSelectError,
    bound_udp_ports,
    can_interfaces,
    multicast_loops_back,
    select_bus,
    sim_namespace,
)

CH = ("can0", "can1")


def probes(af_can=None, links=("can0", "can1"), multicast=None):
    return {"af_can": lambda: af_can, "links": lambda: list(links), "multicast": lambda: multicast}


def test_auto_picks_socketcan_when_vcan_links_are_up():
    c = select_bus("auto", CH, run_id=7, **probes())
    assert c.interface == "socketcan" and c.channels == {"can0": "can0", "can1": "can1"}
    assert "can0" in c.reason and c.separate_process


def test_auto_falls_back_to_multicast_then_virtual_with_reasons():
    c = select_bus("auto", CH, run_id=7, **probes(af_can="the kernel has no SocketCAN"))
    assert c.interface == "udp_multicast" and "no SocketCAN" in c.reason and c.port is not None
    assert len(set(c.channels.values())) == 2  # one multicast group per robot channel
    c = select_bus("auto", CH, run_id=7, **probes(af_can="no AF_CAN", multicast="no route"))
    assert c.interface == "virtual" and "no route" in c.reason and not c.separate_process
    assert c.channels["can0"] != c.channels["can1"]


def test_auto_with_too_few_can_links_does_not_pick_socketcan():
    c = select_bus("auto", CH, run_id=7, **probes(links=("can0", "vcan0")))
    assert c.interface == "udp_multicast" and "no CAN link up named can1" in c.reason


def test_runs_get_their_own_channels_so_concurrent_runs_do_not_cross_talk():
    a = select_bus("virtual", CH, run_id=1, **probes())
    b = select_bus("virtual", CH, run_id=2, **probes())
    assert set(a.channels.values()).isdisjoint(b.channels.values())
    ma = select_bus("udp_multicast", CH, run_id=1, **probes())
    mb = select_bus("udp_multicast", CH, run_id=2, **probes())
    assert ma.port != mb.port


def test_explicit_socketcan_without_kernel_support_is_refused_with_the_alternative():
    with pytest.raises(BusSelectError, match="udp_multicast"):
        select_bus("socketcan", CH, **probes(af_can="the kernel has no SocketCAN (errno 97)"))
    with pytest.raises(BusSelectError, match="must be one of"):
        select_bus("pcan", CH, **probes())


def test_host_probes_run_here():
    # Facts of this host, not assumptions: the probes answer without raising.
    assert isinstance(can_interfaces(), list)
    assert multicast_loops_back() in (None,) or isinstance(multicast_loops_back(), str)


def test_bound_udp_ports_reads_proc_net(tmp_path):
    (tmp_path / "udp").write_text(
        "  sl  local_address rem_address   st tx_queue rx_queue tr tm->when retrnsmt   uid  timeout inode\n"
        "   1: 00000000:A8AC 00000000:0000 07 00000000:00000000 00:00000000 00000000     0        0 1 2 0\n"
        "   2: 0100007F:0035 00000000:0000 07 00000000:00000000 00:00000000 00000000     0        0 1 2 0\n"
    )
    assert bound_udp_ports(tmp_path) == {0xA8AC, 53}  # udp6 missing: skipped


def test_bound_udp_ports_sees_a_socket_of_this_process():
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("0.0.0.0", 0))
        assert s.getsockname()[1] in bound_udp_ports()


def test_sim_namespace_skips_ports_another_run_is_bound_to():
    from amber_hil.drivers.bus import udp_multicast_address

    names = ["can0", "can1"]
    first = {udp_multicast_address(n, "amber7-")[1] for n in names}
    assert sim_namespace("udp_multicast", names, 7, in_use=set) == "amber7-"
    chosen = sim_namespace("udp_multicast", names, 7, in_use=lambda: {min(first)})
    assert chosen != "amber7-" and chosen.startswith("amber7-")
    assert not {udp_multicast_address(n, chosen)[1] for n in names} & first
    assert sim_namespace("virtual", names, 7, in_use=lambda: set(range(65536))) == "amber7-"
    with pytest.raises(BusSelectError, match="no free UDP ports"):
        sim_namespace("udp_multicast", names, 7, in_use=lambda: set(range(65536)))
