"""The server's benchmarks: each starts a real ``stalkbot serve`` (:mod:`server.bench.serving`)
or the real controller and measures it from outside, as its users would see it. The CLI's
``stalkbot bench ...`` commands call them; their figures are printed and recorded, never asserted
on."""
