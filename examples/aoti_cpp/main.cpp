// Runs a polarbev AOTInductor package (polarbev export --aoti engine.pt2) from C++.
// Usage: run_engine engine.pt2 [device] [B N H W]   (default: cuda 1 6 224 480, the package's shape)
#include <torch/csrc/inductor/aoti_package/model_package_loader.h>
#include <torch/torch.h>

#include <iostream>
#include <string>
#include <vector>

int main(int argc, char** argv) {
  if (argc < 2) {
    std::cerr << "usage: run_engine engine.pt2 [device] [B N H W]\n";
    return 2;
  }
  torch::Device device(argc > 2 ? argv[2] : "cuda");
  std::vector<int64_t> shape = {1, 6, 3, 224, 480};  // images (B, N, 3, H, W)
  if (argc > 6) shape = {std::stoll(argv[3]), std::stoll(argv[4]), 3, std::stoll(argv[5]), std::stoll(argv[6])};
  torch::NoGradGuard no_grad;
  torch::inductor::AOTIModelPackageLoader loader(argv[1]);
  auto images = torch::randint(0, 256, shape, torch::dtype(torch::kUInt8).device(device));  // RGB pixels 0..255
  auto lidar2img = torch::eye(4, torch::dtype(torch::kFloat32).device(device)).expand({shape[0], shape[1], 4, 4});
  std::vector<torch::Tensor> outputs = loader.run({images, lidar2img.contiguous()});
  // outputs: Cartesian (B, 5, X, Y) and polar (B, 5, A, R) head maps (channels 0-1 segmentation logits,
  // 2-3 offset, 4 centerness) and the heights (B, T, A, R) in metres
  auto vehicles = outputs[0].slice(1, 0, 2).argmax(1).eq(1).sum().item<int64_t>();
  std::cout << "cartesian " << outputs[0].sizes() << ", vehicle cells " << vehicles << "\n";
  return 0;
}
