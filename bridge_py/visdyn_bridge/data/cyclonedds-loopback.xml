<?xml version="1.0" encoding="UTF-8"?>
<!-- Cyclone DDS restricted to loopback: no DDS traffic leaves the machine.
     Unicast discovery to 127.0.0.1 (lo has no multicast flag here).
     The 4 MB receive buffer keeps multi-MB images Rust->Python lossless. -->
<CycloneDDS xmlns="https://cdds.io/config">
  <Domain Id="any">
    <General>
      <Interfaces>
        <NetworkInterface name="lo"/>
      </Interfaces>
      <AllowMulticast>false</AllowMulticast>
    </General>
    <Discovery>
      <ParticipantIndex>auto</ParticipantIndex>
      <MaxAutoParticipantIndex>32</MaxAutoParticipantIndex>
      <Peers>
        <Peer address="127.0.0.1"/>
      </Peers>
    </Discovery>
    <Internal>
      <SocketReceiveBufferSize min="4MB"/>
    </Internal>
  </Domain>
</CycloneDDS>
