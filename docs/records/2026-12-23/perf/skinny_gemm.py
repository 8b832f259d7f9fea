import torch, time
torch.set_num_threads(1)
def tm(fn, n=300):
    fn(); t0 = time.perf_counter()
    for _ in range(n): fn()
    return (time.perf_counter() - t0) / n * 1e6
B=1024
for (K, N) in [(1, 64), (5, 64), (2, 64), (64, 18), (64, 5), (64, 15), (18, 64), (69, 64), (64, 64)]:
    a = torch.randn(3, B, K); w = torch.randn(3, K, N); wt = torch.randn(3, N, K)
    print(f"K={K:3d} N={N:3d}  a@w(KxN) {tm(lambda: torch.bmm(a, w)):7.0f}  a@wt.T {tm(lambda: torch.bmm(a, wt.transpose(-1,-2))):7.0f}  (w.T@a.T).T {tm(lambda: torch.bmm(w.transpose(-1,-2), a.transpose(-1,-2))):7.0f} (wt@a.T) {tm(lambda: torch.bmm(wt, a.transpose(-1,-2))):7.0f}")
