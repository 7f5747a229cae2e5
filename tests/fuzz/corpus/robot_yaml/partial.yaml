cycle: {period_ms: 2.0}
can: {interface: vcan0}
